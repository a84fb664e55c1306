/* The optional compiled part of the simulator (kinova_bcil/drivers/sim/native.py builds and loads it): three hot
 * pieces of a lock-step period, each with a pure-Python path it must match to the bit (the tests run both).
 *
 * position_loop(...): one tick of the six actuators' PID position loops, position_loop.python_loop's arithmetic.
 * TargetTaker: the five 0x14 frames of a period that only set a target, as KinovaSimBus._answer takes them.
 *
 * ValueFrames(message_type, arbitration_ids, scales)(timestamp, a, b, c) -> list of can.Message, frame i carrying
 * the four float32 words (0, a[i] * scales[0], b[i] * scales[1], c[i] * scales[2]); a, b, c are float64 buffers
 * (numpy arrays) as long as arbitration_ids. Each frame is a fresh can.Message whose slots are set through the
 * type's own slot descriptors, as fast_frames sets them, with a fresh bytearray of 16 data bytes.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define N_SLOTS 12
#define N_JOINTS 6
#define WORDS 4

static const char *slot_names[N_SLOTS] = {
    "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
    "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator",
};
#if !defined(__BYTE_ORDER__) || __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the data words are copied as the host stores them: little-endian hosts only (else the Python path)"
#endif

typedef struct {
    PyObject_HEAD
    PyTypeObject *msg_type;
    PyObject *slots[N_SLOTS]; /* the type's member descriptors */
    PyObject *ids;            /* tuple of int */
    PyObject *dlc;
    PyObject *empty;
    Py_ssize_t n;
    double scale[3];
} ValueFrames;

static void vf_dealloc(ValueFrames *self) {
    Py_XDECREF(self->msg_type);
    for (int i = 0; i < N_SLOTS; i++) Py_XDECREF(self->slots[i]);
    Py_XDECREF(self->ids);
    Py_XDECREF(self->dlc);
    Py_XDECREF(self->empty);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int vf_init(ValueFrames *self, PyObject *args, PyObject *kwds) {
    PyObject *type, *ids;
    double s0, s1, s2;
    if (!PyArg_ParseTuple(args, "O!O!(ddd)", &PyType_Type, &type, &PyTuple_Type, &ids, &s0, &s1, &s2)) return -1;
    self->msg_type = (PyTypeObject *)Py_NewRef(type);
    for (int i = 0; i < N_SLOTS; i++) {
        PyObject *d = PyObject_GetAttrString(type, slot_names[i]);
        if (d == NULL) return -1;
        if (!PyObject_TypeCheck(d, &PyMemberDescr_Type) || Py_TYPE(d)->tp_descr_set == NULL) {
            Py_DECREF(d);
            PyErr_Format(PyExc_TypeError, "%s.%s is not a slot", ((PyTypeObject *)type)->tp_name, slot_names[i]);
            return -1;
        }
        self->slots[i] = d;
    }
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(ids); i++) {
        if (!PyLong_Check(PyTuple_GET_ITEM(ids, i))) {
            PyErr_SetString(PyExc_TypeError, "arbitration ids must be ints");
            return -1;
        }
    }
    self->ids = Py_NewRef(ids);
    self->n = PyTuple_GET_SIZE(ids);
    self->dlc = PyLong_FromLong(WORDS * 4);
    self->empty = PyTuple_New(0);
    if (self->dlc == NULL || self->empty == NULL) return -1;
    self->scale[0] = s0;
    self->scale[1] = s1;
    self->scale[2] = s2;
    return 0;
}

/* float32 as struct's "<f" packs it: the C cast, and an OverflowError where a finite double becomes inf */
static int pack_f32(double x, unsigned char *out) {
    float y = (float)x;
    if (isinf(y) && !isinf(x)) {
        PyErr_SetString(PyExc_OverflowError, "float too large to pack with f format");
        return -1;
    }
    memcpy(out, &y, sizeof y); /* little-endian, as "<f": x86-64 and aarch64 */
    return 0;
}

static int get_column(PyObject *obj, Py_ssize_t n, Py_buffer *view) {
    if (PyObject_GetBuffer(obj, view, PyBUF_STRIDES | PyBUF_FORMAT) < 0) return -1;
    if (view->ndim != 1 || view->shape[0] != n || view->itemsize != sizeof(double) || view->format == NULL ||
        strcmp(view->format, "d") != 0) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "a column must be %zd float64 values", n);
        return -1;
    }
    return 0;
}

static inline double column_at(const Py_buffer *v, Py_ssize_t i) {
    double x;
    memcpy(&x, (const char *)v->buf + i * v->strides[0], sizeof x);
    return x;
}

static PyObject *vf_call(ValueFrames *self, PyObject *args, PyObject *kwds) {
    PyObject *ts, *ca, *cb, *cc;
    if (kwds != NULL && PyDict_GET_SIZE(kwds)) {
        PyErr_SetString(PyExc_TypeError, "ValueFrames takes no keyword arguments");
        return NULL;
    }
    if (!PyArg_UnpackTuple(args, "ValueFrames", 4, 4, &ts, &ca, &cb, &cc)) return NULL;
    if (!PyFloat_Check(ts)) {
        PyErr_SetString(PyExc_TypeError, "timestamp must be a float");
        return NULL;
    }
    Py_buffer cols[3];
    PyObject *objs[3] = {ca, cb, cc};
    int got = 0;
    PyObject *out = NULL;
    for (; got < 3; got++)
        if (get_column(objs[got], self->n, &cols[got]) < 0) goto done;
    out = PyList_New(self->n);
    if (out == NULL) goto done;
    for (Py_ssize_t i = 0; i < self->n; i++) {
        unsigned char data[WORDS * 4];
        if (pack_f32(0.0, data) < 0) goto fail;
        for (int k = 0; k < 3; k++)
            if (pack_f32(column_at(&cols[k], i) * self->scale[k], data + 4 * (k + 1)) < 0) goto fail;
        PyObject *m = self->msg_type->tp_new(self->msg_type, self->empty, NULL);
        if (m == NULL) goto fail;
        PyList_SET_ITEM(out, i, m); /* the list owns it from here, also on failure */
        PyObject *buf = PyByteArray_FromStringAndSize((const char *)data, sizeof data);
        if (buf == NULL) goto fail;
        PyObject *values[N_SLOTS] = {
            ts, PyTuple_GET_ITEM(self->ids, i), Py_True, Py_False, Py_False, Py_None,
            self->dlc, buf, Py_True, Py_True, Py_True, Py_False,
        };
        for (int k = 0; k < N_SLOTS; k++) {
            PyObject *d = self->slots[k];
            if (Py_TYPE(d)->tp_descr_set(d, m, values[k]) < 0) {
                Py_DECREF(buf);
                goto fail;
            }
        }
        Py_DECREF(buf);
    }
    goto done;
fail:
    Py_CLEAR(out);
done:
    for (int k = 0; k < got; k++) PyBuffer_Release(&cols[k]);
    return out;
}

static PyTypeObject ValueFramesType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "_native.ValueFrames",
    .tp_basicsize = sizeof(ValueFrames),
    .tp_dealloc = (destructor)vf_dealloc,
    .tp_call = (ternaryfunc)vf_call,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "ValueFrames(message_type, arbitration_ids, scales)(timestamp, a, b, c) -> list of frames",
    .tp_init = (initproc)vf_init,
    .tp_new = PyType_GenericNew,
};

/* ------------------------------------------------------------------------------------------- a period's targets */

/* TargetTaker(actuators, have, targets, first_id, rad).take(bus, msg) -> bool: KinovaSimBus._answer's first branch, for
 * the frames it answers with nothing: a well-formed, finite POSITION_CMD_ALL (0x14, CAN FD, 16 bytes) from the host
 * to joint j = arbitration_id - first_id (0..5), not yet had this period (have[j] false), with more than one joint
 * still missing (bus._missing > 1) and actuators.mode "position". Then, as Python does it: targets[j] = angle (deg)
 * x rad, have[j] = True, bus._missing -= 1, and True. Anything else: False and nothing touched (Python answers). */
typedef struct {
    PyObject_HEAD
    PyObject *actuators, *have, *targets, *position, *missing_name, *mode_name, *one;
    long first_id;
    double rad;
} TargetTaker;

static int tt_traverse(TargetTaker *self, visitproc visit, void *arg) {
    Py_VISIT(self->actuators);
    Py_VISIT(self->have);
    Py_VISIT(self->targets);
    return 0;
}

static int tt_clear(TargetTaker *self) {
    Py_CLEAR(self->actuators);
    Py_CLEAR(self->have);
    Py_CLEAR(self->targets);
    Py_CLEAR(self->position);
    Py_CLEAR(self->missing_name);
    Py_CLEAR(self->mode_name);
    Py_CLEAR(self->one);
    return 0;
}

static void tt_dealloc(TargetTaker *self) {
    PyObject_GC_UnTrack(self);
    tt_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int tt_init(TargetTaker *self, PyObject *args, PyObject *kwds) {
    PyObject *actuators, *have, *targets;
    if (!PyArg_ParseTuple(args, "OO!O!ld", &actuators, &PyList_Type, &have, &PyList_Type, &targets, &self->first_id,
                          &self->rad))
        return -1;
    Py_XSETREF(self->actuators, Py_NewRef(actuators));
    Py_XSETREF(self->have, Py_NewRef(have));
    Py_XSETREF(self->targets, Py_NewRef(targets));
    Py_XSETREF(self->position, PyUnicode_InternFromString("position"));
    Py_XSETREF(self->missing_name, PyUnicode_InternFromString("_missing"));
    Py_XSETREF(self->mode_name, PyUnicode_InternFromString("mode"));
    Py_XSETREF(self->one, PyLong_FromLong(1));
    return self->position && self->missing_name && self->mode_name && self->one ? 0 : -1;
}

/* 1: taken; 0: not this case (Python answers it); -1: an error */
static int tt_try(TargetTaker *self, PyObject *bus, PyObject *msg) {
    static PyObject *s_fd, *s_id, *s_data;
    if (s_fd == NULL && ((s_fd = PyUnicode_InternFromString("is_fd")) == NULL ||
                         (s_id = PyUnicode_InternFromString("arbitration_id")) == NULL ||
                         (s_data = PyUnicode_InternFromString("data")) == NULL))
        return -1;
    PyObject *o = PyObject_GetAttr(msg, s_fd);
    if (o == NULL) return 0;
    int fd = PyObject_IsTrue(o);
    Py_DECREF(o);
    if (fd != 1) return fd < 0 ? -1 : 0;
    o = PyObject_GetAttr(msg, s_id);
    if (o == NULL) return 0;
    long j = PyLong_CheckExact(o) ? PyLong_AsLong(o) - self->first_id : -1;
    Py_DECREF(o);
    if (PyErr_Occurred()) { /* an identifier beyond a C long: not a joint's, Python answers it */
        PyErr_Clear();
        return 0;
    }
    if (j < 0 || j >= N_JOINTS || PyList_GET_SIZE(self->have) != N_JOINTS) return 0;
    o = PyObject_GetAttr(msg, s_data);
    if (o == NULL) return 0;
    Py_buffer v;
    if (PyObject_GetBuffer(o, &v, PyBUF_SIMPLE) < 0) {
        Py_DECREF(o);
        PyErr_Clear();
        return 0;
    }
    float pos32 = 0.0f, torque32 = 0.0f;
    int sized = v.len == 16;
    if (sized) {
        memcpy(&pos32, v.buf, 4);
        memcpy(&torque32, (char *)v.buf + 8, 4);
    }
    PyBuffer_Release(&v);
    Py_DECREF(o);
    double pos = pos32, torque = torque32;
    if (!sized || !isfinite(pos) || !isfinite(torque)) return 0;
    int had = PyObject_IsTrue(PyList_GET_ITEM(self->have, j));
    if (had != 0) return had < 0 ? -1 : 0;
    PyObject *missing = PyObject_GetAttr(bus, self->missing_name);
    if (missing == NULL) return -1;
    int more = PyObject_RichCompareBool(missing, self->one, Py_GT);
    if (more != 1) {
        Py_DECREF(missing);
        return more < 0 ? -1 : 0;
    }
    PyObject *mode = PyObject_GetAttr(self->actuators, self->mode_name);
    int positional = mode == NULL ? -1 : PyObject_RichCompareBool(mode, self->position, Py_EQ);
    Py_XDECREF(mode);
    if (positional != 1) {
        Py_DECREF(missing);
        return positional < 0 ? -1 : 0;
    }
    PyObject *target = PyFloat_FromDouble(pos * self->rad);
    PyObject *left = PyNumber_Subtract(missing, self->one);
    Py_DECREF(missing);
    int bad = target == NULL || left == NULL || PyList_SetItem(self->targets, j, Py_NewRef(target)) < 0 ||
              PyList_SetItem(self->have, j, Py_NewRef(Py_True)) < 0 ||
              PyObject_SetAttr(bus, self->missing_name, left) < 0;
    Py_XDECREF(target);
    Py_XDECREF(left);
    return bad ? -1 : 1;
}

static PyObject *tt_take(TargetTaker *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "take(bus, msg)");
        return NULL;
    }
    int r = tt_try(self, args[0], args[1]);
    if (r < 0) return NULL;
    return PyBool_FromLong(r);
}

static PyMethodDef tt_methods[] = {
    {"take", (PyCFunction)(void (*)(void))tt_take, METH_FASTCALL,
     "take(bus, msg) -> bool: a 0x14 that only sets its joint's target, taken (see the type's comment)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject TargetTakerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "_native.TargetTaker",
    .tp_basicsize = sizeof(TargetTaker),
    .tp_dealloc = (destructor)tt_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "TargetTaker(actuators, have, targets, first_id, rad): the period's target-only 0x14 frames, taken",
    .tp_traverse = (traverseproc)tt_traverse,
    .tp_clear = (inquiry)tt_clear,
    .tp_methods = tt_methods,
    .tp_init = (initproc)tt_init,
    .tp_new = PyType_GenericNew,
};

/* ------------------------------------------------------------------------------------------------ position loop */

static int doubles(PyObject *obj, const char *what, Py_buffer *view, int writable) {
    int flags = PyBUF_STRIDES | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->ndim != 1 || view->shape[0] != N_JOINTS || view->itemsize != 8 || view->format == NULL ||
        !(strcmp(what, "saturations") == 0 ? strcmp(view->format, "l") == 0 || strcmp(view->format, "q") == 0
                                           : strcmp(view->format, "d") == 0)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "%s must be a (6,) array of 8-byte values", what);
        return -1;
    }
    return 0;
}

static inline char *at(const Py_buffer *v, int j) { return (char *)v->buf + j * v->strides[0]; }

static int floats(PyObject *list, const char *what, double *out) {
    if (!PyList_CheckExact(list) || PyList_GET_SIZE(list) != N_JOINTS) {
        PyErr_Format(PyExc_TypeError, "%s must be a list of 6 floats", what);
        return -1;
    }
    for (int j = 0; j < N_JOINTS; j++) {
        out[j] = PyFloat_AsDouble(PyList_GET_ITEM(list, j));
        if (out[j] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

static int store(PyObject *list, const double *values) {
    for (int j = 0; j < N_JOINTS; j++) {
        PyObject *f = PyFloat_FromDouble(values[j]);
        if (f == NULL) return -1;
        PyList_SetItem(list, j, f); /* steals f, drops the old item */
    }
    return 0;
}

/* position_loop(q, dq, g, targets, prev, integral, kp, kd, ki_tick, torque_limit, coulomb, inv_tick, inv_vc,
 *               saturations, drive, ctrl, friction)
 * q, dq: the joints' angles (rad) and speeds (rad/s), float64 (6,); g: the gravity feedforward (Nm) or None;
 * targets, kp, kd, ki_tick, torque_limit, coulomb: lists of 6 floats; prev, integral: lists of 6 floats, updated
 * (the targets held now, the integral after this tick); saturations: int64 (6,), counted up; drive, ctrl,
 * friction: float64 (6,), written: the saturated drive torque (into both) and the Coulomb friction (Nm) to hold
 * over the tick. */
static PyObject *position_loop(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 17) {
        PyErr_SetString(PyExc_TypeError, "position_loop takes 17 arguments");
        return NULL;
    }
    static const char *bufs[] = {"q", "dq", "g", "saturations", "drive", "ctrl", "friction"};
    PyObject *bobj[7] = {args[0], args[1], args[2], args[13], args[14], args[15], args[16]};
    Py_buffer b[7];
    int got = 0, ok = 0;
    double pcs[N_JOINTS], prev[N_JOINTS], integ[N_JOINTS], kp[N_JOINTS], kd[N_JOINTS], kit[N_JOINTS],
        tl[N_JOINTS], fc[N_JOINTS];
    for (; got < 7; got++) {
        if (got == 2 && bobj[2] == Py_None) {
            b[2].obj = NULL;
            continue;
        }
        if (doubles(bobj[got], bufs[got], &b[got], got >= 3) < 0) goto done;
    }
    if (floats(args[3], "targets", pcs) < 0 || floats(args[4], "prev", prev) < 0 ||
        floats(args[5], "integral", integ) < 0 || floats(args[6], "kp", kp) < 0 || floats(args[7], "kd", kd) < 0 ||
        floats(args[8], "ki_tick", kit) < 0 || floats(args[9], "torque_limit", tl) < 0 ||
        floats(args[10], "coulomb", fc) < 0)
        goto done;
    double inv_t = PyFloat_AsDouble(args[11]), inv_vc = PyFloat_AsDouble(args[12]);
    if (PyErr_Occurred()) goto done;
    for (int j = 0; j < N_JOINTS; j++) {
        double qj, v, gj = 0.0;
        memcpy(&qj, at(&b[0], j), 8);
        memcpy(&v, at(&b[1], j), 8);
        if (b[2].obj != NULL) memcpy(&gj, at(&b[2], j), 8);
        double pc = pcs[j];
        double e = pc - qj;
        /* the Python expression's order: ((kd (..) + kp e) + integral) + g */
        double u = kd[j] * ((pc - prev[j]) * inv_t - v) + kp[j] * e + integ[j] + gj;
        prev[j] = pc;
        double lim = tl[j];
        if (u > lim || u < -lim) {
            long long n;
            memcpy(&n, at(&b[3], j), 8);
            n += 1;
            memcpy(at(&b[3], j), &n, 8);
            if ((e > 0.0) == (u > 0.0)) e = 0.0;
            u = u > 0.0 ? lim : -lim;
        }
        integ[j] += kit[j] * e;
        double fr = -fc[j] * tanh(v * inv_vc);
        memcpy(at(&b[4], j), &u, 8);
        memcpy(at(&b[5], j), &u, 8);
        memcpy(at(&b[6], j), &fr, 8);
    }
    if (store(args[4], prev) < 0 || store(args[5], integ) < 0) goto done;
    ok = 1;
done:
    for (int k = 0; k < got; k++)
        if (b[k].obj != NULL) PyBuffer_Release(&b[k]);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef native_methods[] = {
    {"position_loop", (PyCFunction)(void (*)(void))position_loop, METH_FASTCALL,
     "One tick of the six actuators' position loops (position_loop.python_loop's arithmetic)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT, "_native", "The simulator's compiled part: reply frames, target commands and the actuators' loops.", -1,
    native_methods,
};

PyMODINIT_FUNC PyInit__native(void) {
    if (PyType_Ready(&ValueFramesType) < 0 || PyType_Ready(&TargetTakerType) < 0) return NULL;
    PyObject *m = PyModule_Create(&native_module);
    if (m == NULL) return NULL;
    if (PyModule_AddObjectRef(m, "ValueFrames", (PyObject *)&ValueFramesType) < 0 ||
        PyModule_AddObjectRef(m, "TargetTaker", (PyObject *)&TargetTakerType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
