/* A stand-in for Kinova's Gen2 SDK libraries, for the project's tests. The project's own code: it exports the
 * calls kinova_bcil.drivers.kinova_sdk.binding declares, with the same struct layouts, and routes every device
 * transaction (RS-485 messages, getters, trajectory points) to one backend callback that the test suite registers
 * with FakeKinova_SetBackend (Python bridges it to the simulated arms). The device list, the active device, the
 * RS-485 switch and the fault hooks live here, at the C boundary, so the binding meets them as it would meet the
 * real library.
 *
 * Build: cc -shared -fPIC -O1 -DRS485_PREFIX=OpenRS485_ fake_kinova.c -o Kinova.API.USBCommandLayerUbuntu.so
 * RS485_PREFIX picks the flavour of the RS-485 names (OpenRS485_, RS485_, Communication_OpenRS485_, ...).
 */
#include <stdint.h>
#include <string.h>

#ifndef RS485_PREFIX
#define RS485_PREFIX OpenRS485_
#endif
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define RS(name) CAT(RS485_PREFIX, name)
#define EXPORT __attribute__((visibility("default")))

enum { OK = 1, NO_DEVICE = 1015, RS485_TIMEOUT = 1020, COMM_TIMEOUT = 1022, NACK = 9999,
       INVALID_PARAM = 2100, NOT_INITIALISED = 2101 };

typedef struct { float a[7]; } angular_info;                      /* 28 bytes */
typedef struct { angular_info actuators; float fingers[3]; } angular_position; /* 40 */
typedef struct { int type; float delay; float cartesian[6]; angular_info actuators; int hand_mode;
                 float fingers[3]; } user_position;             /* 76 */
typedef struct { user_position position; int limitations_active; int synchro_type; float limitation[9]; }
    trajectory_point;                                           /* 120 */
typedef struct { char serial[20]; char model[20]; int major, minor, release, type, id; } kinova_device; /* 60 */
typedef struct { int16_t command; uint8_t src, dst; union { uint8_t b[16]; float f[4]; uint32_t u[4]; } data; }
    rs485_message;                                              /* 20 */

_Static_assert(sizeof(angular_position) == 40, "AngularPosition");
_Static_assert(sizeof(trajectory_point) == 120, "TrajectoryPoint");
_Static_assert(sizeof(kinova_device) == 60, "KinovaDevice");
_Static_assert(sizeof(rs485_message) == 20, "RS485_Message");

/* What the backend is asked to do; `device` is the active device's index. */
enum { OP_RS485_WRITE = 1, OP_RS485_READ = 2, OP_GET_POSITION = 3, OP_GET_VELOCITY = 4, OP_GET_FORCE = 5,
       OP_GET_FORCE_GF = 6, OP_TRAJECTORY = 7, OP_TORQUE_ZERO = 8, OP_START_CONTROL = 9, OP_STOP_CONTROL = 10,
       OP_RS485_ACTIVATE = 11, OP_ERASE = 12, OP_TORQUE_COMMAND = 13, OP_SWITCH_TORQUE = 14 };
typedef int (*backend_fn)(int op, int device, void *buf, int n, int *out);

/* Fault kinds of FakeKinova_SetFault. */
enum { FAULT_NONE = 0, FAULT_NACK = 1, FAULT_TIMEOUT = 2, FAULT_SHORT_READ = 3, FAULT_UNPLUG = 4 };

#define MAX_DEVICES 20
static kinova_device devices[MAX_DEVICES];
static int rs485_on[MAX_DEVICES];
static int n_devices, active = -1, initialised, comm_initialised;
static backend_fn backend;
static int fault_kind, fault_after, fault_count;
static long transactions, switches;

EXPORT int FakeKinova_SetBackend(backend_fn fn) { backend = fn; return OK; }

EXPORT int FakeKinova_AddDevice(const char *serial, const char *model, int major, int minor, int release) {
    if (n_devices >= MAX_DEVICES) return INVALID_PARAM;
    kinova_device *d = &devices[n_devices];
    memset(d, 0, sizeof *d);
    strncpy(d->serial, serial, sizeof d->serial - 1);
    strncpy(d->model, model, sizeof d->model - 1);
    d->major = major; d->minor = minor; d->release = release; d->id = n_devices;
    rs485_on[n_devices] = 0;
    return ++n_devices;
}

/* Forget every device and fault and the API's state: a fresh library, as after unloading it. */
EXPORT void FakeKinova_Reset(void) {
    n_devices = 0; active = -1; initialised = 0; comm_initialised = 0;
    fault_kind = FAULT_NONE; fault_after = 0; fault_count = 0; transactions = 0; switches = 0;
}

/* From the `after`-th device transaction on, `count` of them (-1: all) meet the fault `kind`. */
EXPORT void FakeKinova_SetFault(int kind, int after, int count) {
    fault_kind = kind; fault_after = after; fault_count = count; transactions = 0;
}

/* Power-cycling an arm is the only way back from RS-485 mode. */
EXPORT void FakeKinova_PowerCycle(int device) { if (device >= 0 && device < n_devices) rs485_on[device] = 0; }
EXPORT long FakeKinova_Transactions(void) { return transactions; }
EXPORT long FakeKinova_Switches(void) { return switches; }
EXPORT int FakeKinova_ActiveDevice(void) { return active; }

/* The fault this transaction meets, if any. */
static int fault_now(void) {
    long k = transactions++;
    if (fault_kind == FAULT_NONE || k < fault_after) return FAULT_NONE;
    if (fault_count >= 0 && k >= (long)fault_after + fault_count) return FAULT_NONE;
    return fault_kind;
}

/* One device transaction: the checks every call makes, the fault, then the backend. */
static int transact(int op, void *buf, int n, int *out, int api_call) {
    if (!initialised && !comm_initialised) return NOT_INITIALISED;
    if (active < 0) return NO_DEVICE;
    int f = fault_now();
    if (f == FAULT_UNPLUG) { fault_count = -1; return NO_DEVICE; } /* an unplugged arm stays unplugged */
    if (f == FAULT_NACK) return NACK;
    /* a timeout is an answer that does not come: RS-485 reads and the API's calls meet it, writes do not */
    if (f == FAULT_TIMEOUT && op != OP_RS485_WRITE) return op == OP_RS485_READ ? RS485_TIMEOUT : COMM_TIMEOUT;
    if (api_call && rs485_on[active]) return COMM_TIMEOUT; /* the base's API is off in RS-485 mode */
    if (!backend) return COMM_TIMEOUT;
    int code = backend(op, active, buf, n, out);
    /* a short read: only the first half of the messages waiting come back, the rest are lost */
    if (f == FAULT_SHORT_READ && op == OP_RS485_READ && out && *out > 0) *out /= 2;
    return code;
}

static int unplugged(void) { return fault_kind == FAULT_UNPLUG && fault_count < 0 && transactions > fault_after; }

static int init_common(void) {
    if (n_devices == 0 || unplugged()) return NO_DEVICE;
    if (active < 0) active = 0; /* the SDK makes the first arm it finds the active one */
    return OK;
}

EXPORT int InitAPI(void) { int c = init_common(); if (c == OK) initialised = 1; return c; }
EXPORT int CloseAPI(void) { initialised = 0; active = -1; return OK; }
EXPORT int InitCommunication(void) { int c = init_common(); if (c == OK) comm_initialised = 1; return c; }
EXPORT int CloseCommunication(void) { comm_initialised = 0; active = -1; return OK; }
EXPORT int RefresDevicesList(void) { return initialised || comm_initialised ? OK : NOT_INITIALISED; }

EXPORT int GetDevices(kinova_device list[MAX_DEVICES], int *result) {
    if (!initialised && !comm_initialised) { *result = NOT_INITIALISED; return 0; }
    if (unplugged()) { *result = NO_DEVICE; return 0; }
    for (int i = 0; i < n_devices; i++) list[i] = devices[i];
    *result = n_devices ? OK : NO_DEVICE;
    return n_devices;
}

EXPORT int SetActiveDevice(kinova_device d) {
    if (!initialised && !comm_initialised) return NOT_INITIALISED;
    for (int i = 0; i < n_devices; i++)
        if (strncmp(devices[i].serial, d.serial, sizeof d.serial) == 0) {
            if (i != active) switches++;
            active = i;
            return OK;
        }
    return NO_DEVICE;
}

EXPORT int GetAPIVersion(int v[3]) {
    if (!initialised) return NOT_INITIALISED;
    v[0] = 5; v[1] = 2; v[2] = 0;
    return OK;
}

static int getter(int op, angular_position *ap) {
    memset(ap, 0, sizeof *ap);
    int n = 0;
    return transact(op, ap->actuators.a, 7, &n, 1);
}

EXPORT int GetAngularPosition(angular_position *ap) { return getter(OP_GET_POSITION, ap); }
EXPORT int GetAngularVelocity(angular_position *ap) { return getter(OP_GET_VELOCITY, ap); }
EXPORT int GetAngularForce(angular_position *ap) { return getter(OP_GET_FORCE, ap); }
EXPORT int GetAngularForceGravityFree(angular_position *ap) { return getter(OP_GET_FORCE_GF, ap); }

EXPORT int SendAdvanceTrajectory(trajectory_point p) { int n = 0; return transact(OP_TRAJECTORY, &p, 1, &n, 1); }
EXPORT int SendBasicTrajectory(trajectory_point p) { int n = 0; return transact(OP_TRAJECTORY, &p, 1, &n, 1); }
EXPORT int EraseAllTrajectories(void) { int n = 0; return transact(OP_ERASE, 0, 0, &n, 1); }
EXPORT int StartControlAPI(void) { int n = 0; return transact(OP_START_CONTROL, 0, 0, &n, 1); }
EXPORT int StopControlAPI(void) { int n = 0; return transact(OP_STOP_CONTROL, 0, 0, &n, 1); }
EXPORT int SetAngularControl(void) { return initialised ? OK : NOT_INITIALISED; }
EXPORT int SetTorqueZero(int address) { int n = 0; return transact(OP_TORQUE_ZERO, 0, address, &n, 1); }
EXPORT int SetTorqueSafetyFactor(float f) { return initialised && f >= 0 && f <= 1 ? OK : INVALID_PARAM; }
EXPORT int SwitchTrajectoryTorque(int type) { int n = 0; return transact(OP_SWITCH_TORQUE, 0, type, &n, 1); }
EXPORT int SendAngularTorqueCommand(float command[70]) {
    int n = 0;
    return transact(OP_TORQUE_COMMAND, command, 70, &n, 1);
}

EXPORT int RS(Activate)(void) {
    int n = 0;
    int code = transact(OP_RS485_ACTIVATE, 0, 0, &n, 0);
    if (code == OK) rs485_on[active] = 1;
    return code;
}

EXPORT int RS(Write)(rs485_message *msgs, int count, int *sent) {
    *sent = 0;
    if (count < 0 || count > 50) return INVALID_PARAM;
    if (active >= 0 && !rs485_on[active]) return COMM_TIMEOUT; /* the actuators do not hear the host yet */
    return transact(OP_RS485_WRITE, msgs, count, sent, 0);
}

EXPORT int RS(Read)(rs485_message *msgs, int wanted, int *received) {
    *received = 0;
    if (wanted < 0 || wanted > 50) return INVALID_PARAM;
    if (active >= 0 && !rs485_on[active]) return COMM_TIMEOUT;
    return transact(OP_RS485_READ, msgs, wanted, received, 0);
}
