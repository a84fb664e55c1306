"""The autonomous phase's network side (Sec. III-C): slave response in, predicted master response out, every 20 ms.

`Policy.step` normalises the slave's (theta, dtheta, tau), advances the LSTM by one step carrying (h, c), and
denormalises the predicted (theta_m_hat, dtheta_m_hat, tau_m_hat). Three interchangeable backends:

- "torch": the trained nn.Module, one step, torch.inference_mode, oneDNN switched off around the call. oneDNN is fast
  for batched training but its per-call setup dominates a batch-1, one-step call
  (`python benchmarks/bench_learning.py` times both, its policy table).
- "fast": the same maths as four fused LSTM cells in numpy float32, all buffers preallocated. Each layer is one
  matrix-vector product [W_ih | W_hh | b] @ [x; h; 1] and one tanh over the four gates: the sigmoid gates use
  sigmoid(z) = (tanh(z / 2) + 1) / 2 with the 1/2 folded into the weights, so there is no exp and no extra pass.
- "onnx": an onnxruntime session of the single-step graph written by export.py.

Safety: a NaN (or infinite) input or output raises LearningError, so NaN is never passed to the controller. An input
more than `margin` beyond the normalised training range counts as an out-of-range event (property
`out_of_range_count`, a RuntimeWarning the first time) and is clipped to that margin, because an LSTM driven far
outside what it saw in training gives meaningless answers.

Ablation: with `hold_torque` the six slave-torque inputs are replaced by their training mean at every step
(`held_torque`), so the network sees its other inputs as they come and no force at all: what it does then shows what
the force channel was worth (`bcil evaluate --ablate force`).
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path
from typing import Literal, TypedDict, Unpack

import numpy as np
import numpy.typing as npt
import torch

from kinova_bcil.errors import LearningError
from kinova_bcil.learning.checkpoint import Checkpoint, load_checkpoint
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.learning.precision import mkldnn

Backend = Literal["torch", "fast", "onnx"]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class _TorchStep:
    def __init__(self, model: BcilLSTM) -> None:
        self.model = model.eval()
        self.x_np = np.zeros((1, 1, model.cfg.input_size), dtype=np.float32)
        self.x_t = torch.from_numpy(self.x_np)  # shares memory: writing x_np updates the tensor
        self.reset()

    def reset(self) -> None:
        self.state = self.model.zero_state(1)

    def __call__(self, xn: F32, deferred: bool = False) -> F32:  # deferred: only _FastStep splits the step
        self.x_np[0, 0] = xn
        with mkldnn(False), torch.inference_mode():
            y, self.state = self.model(self.x_t, self.state)
        return y[0, 0].numpy()


class _FastStep:
    def __init__(self, model: BcilLSTM) -> None:
        cfg = model.cfg
        H = cfg.hidden_size
        self.H, self.n_in, self.L = H, cfg.input_size, cfg.num_layers
        sd = {k: v.detach().cpu().double().numpy() for k, v in model.state_dict().items()}
        # torch gate order is (i, f, g, o); reorder to (i, f, o, g) so the three sigmoid gates are contiguous.
        order = np.r_[0:H, H : 2 * H, 3 * H : 4 * H, 2 * H : 3 * H]
        half = np.r_[np.full(3 * H, 0.5), np.ones(H)][:, None]
        self.W: list[F32] = []
        self.xh: list[F32] = []  # per layer: [input; h; 1]
        for k in range(self.L):
            w = (
                np.concatenate(
                    [
                        sd[f"lstm.weight_ih_l{k}"],
                        sd[f"lstm.weight_hh_l{k}"],
                        (sd[f"lstm.bias_ih_l{k}"] + sd[f"lstm.bias_hh_l{k}"])[:, None],
                    ],
                    axis=1,
                )[order]
                * half
            )
            self.W.append(np.ascontiguousarray(w, dtype=np.float32))
            n = (self.n_in if k == 0 else H) + H + 1
            self.xh.append(np.zeros(n, dtype=np.float32))
        # Split form for the deferred mode: [W_ih | b] on the critical path, W_hh h(t) precomputed for step t + 1.
        self.Wx = [np.ascontiguousarray(np.delete(w, np.s_[w.shape[1] - H - 1 : -1], axis=1)) for w in self.W]
        self.Wh = [np.ascontiguousarray(w[:, w.shape[1] - H - 1 : -1]) for w in self.W]
        self.rec = [np.zeros(4 * H, dtype=np.float32) for _ in range(self.L)]
        self.xb = [np.zeros(w.shape[1], dtype=np.float32) for w in self.Wx]  # [input; 1]
        self.pending = False
        self.c = [np.zeros(H, dtype=np.float32) for _ in range(self.L)]
        self.z = np.zeros(4 * H, dtype=np.float32)
        self.tmp = np.zeros(H, dtype=np.float32)
        self.fc_w = np.ascontiguousarray(sd["fc.weight"], dtype=np.float32)
        self.fc_b = sd["fc.bias"].astype(np.float32)
        self.y = np.zeros(cfg.output_size, dtype=np.float32)
        self.reset()

    def reset(self) -> None:
        for k in range(self.L):
            self.xh[k][:] = 0.0
            self.xh[k][-1] = 1.0  # the bias column's constant input
            self.c[k][:] = 0.0
            self.rec[k][:] = 0.0  # W_hh h(0) with h(0) = 0
            self.xb[k][:] = 0.0
            self.xb[k][-1] = 1.0
        self.pending = False

    def prepare_next(self) -> None:
        """The recurrent half of the next step, W_hh h(t) for every layer; needs only the state, not the input."""
        if self.pending:
            H = self.H
            for k in range(self.L):
                xh = self.xh[k]
                np.matmul(self.Wh[k], xh[xh.shape[0] - H - 1 : -1], out=self.rec[k])
            self.pending = False

    def __call__(self, xn: F32, deferred: bool = False) -> F32:
        H, z, tmp = self.H, self.z, self.tmp
        if deferred:
            self.prepare_next()  # no-op when the caller already ran it in its idle time
            self.xb[0][: self.n_in] = xn
        else:
            self.xh[0][: self.n_in] = xn
        for k in range(self.L):
            xh, c = self.xh[k], self.c[k]
            n_in = xh.shape[0] - H - 1
            if deferred:
                np.matmul(self.Wx[k], self.xb[k], out=z)
                z += self.rec[k]
            else:
                np.matmul(self.W[k], xh, out=z)
            np.tanh(z, out=z)
            s = z[: 3 * H]
            s *= 0.5
            s += 0.5
            c *= z[H : 2 * H]  # f * c
            np.multiply(z[:H], z[3 * H :], out=tmp)  # i * g
            c += tmp
            np.tanh(c, out=tmp)
            h = xh[n_in : n_in + H]
            np.multiply(z[2 * H : 3 * H], tmp, out=h)  # h = o * tanh(c), stored as this layer's recurrent input
            if k + 1 < self.L:
                self.xh[k + 1][:H] = h
                self.xb[k + 1][:H] = h
            else:
                np.matmul(self.fc_w, h, out=self.y)
                self.y += self.fc_b
        self.pending = deferred
        return self.y


class _OnnxStep:
    def __init__(self, model: BcilLSTM, onnx_path: Path | None, threads: int) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise LearningError("backend 'onnx' needs onnxruntime: pip install kinova-bcil[onnx]") from None
        from kinova_bcil.learning.export import export_onnx_model

        if onnx_path is None:
            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "policy.onnx"
                export_onnx_model(model, p)
                data = p.read_bytes()
        else:
            data = Path(onnx_path).read_bytes()
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        self.sess = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
        cfg = model.cfg
        self.x = np.zeros((1, 1, cfg.input_size), dtype=np.float32)
        self.shape = (cfg.num_layers, 1, cfg.hidden_size)
        self.reset()

    def reset(self) -> None:
        self.h = np.zeros(self.shape, dtype=np.float32)
        self.c = np.zeros(self.shape, dtype=np.float32)

    def __call__(self, xn: F32, deferred: bool = False) -> F32:  # deferred: only _FastStep splits the step
        self.x[0, 0] = xn
        y, self.h, self.c = self.sess.run(None, {"x": self.x, "h0": self.h, "c0": self.c})
        return np.asarray(y[0, 0])


class PolicyOptions(TypedDict, total=False):
    """How a Policy runs, the same for `Policy(...)` and `Policy.load(...)`; a missing key takes its default."""

    margin: float  # normalised units beyond the training range before an input counts as out of range (0.5)
    clip: bool  # clip such an input back to the margin (True)
    threads: int  # torch and onnxruntime threads (1)
    onnx_path: Path | str | None  # the exported model for the 'onnx' backend; None exports it in memory
    deferred: bool  # 'fast' only: split each step so the recurrent half runs after the loop's command (False)
    hold_torque: bool  # the force ablation: hold the slave-torque inputs at their training mean (False)


TORQUE_INPUTS = slice(12, 18)  # the slave's tau (Nm) among the network's 18 inputs (theta, dtheta, tau)


def held_torque(x_norm: MinMaxNormalizer) -> tuple[F64, str]:
    """The six values the force ablation feeds for the slave's torques (Nm), and what they are: the training mean
    the normaliser kept, or the middle of the training range for a checkpoint that kept only the range.

    The mean, not zero or the range's middle, so the held input is one the network saw often: the ablation then
    removes the force information, not moves the input somewhere the network never was."""
    values, what = x_norm.typical()
    return values[TORQUE_INPUTS].copy(), what


class Policy:
    """The trained network as the slave's controller runs it: one LSTM step per network period, from the slave's
    response to the master's response predicted one period (20 ms) later, in SI units on both sides.

    Inputs and outputs go through the checkpoint's min-max normalisers; an input more than `margin` beyond the
    training range is counted (`out_of_range_count`), warned about once and, with `clip`, clipped.

    :param ck: the checkpoint: network, normalisers and the configs it was trained with.
    :param backend: "fast" (numpy, the default), "torch" or "onnx" (needs onnxruntime); the three agree to 1e-5.
    :param options: PolicyOptions: margin (normalised units), clip, threads, onnx_path, deferred, hold_torque.
    :raises LearningError: an unknown backend, `deferred` with a backend other than "fast", or "onnx" without
        onnxruntime.
    """

    def __init__(self, ck: Checkpoint, backend: Backend = "fast", **options: Unpack[PolicyOptions]) -> None:
        deferred = options.get("deferred", False)
        if deferred and backend != "fast":
            raise LearningError("deferred=True needs the 'fast' backend")
        self.deferred = deferred
        self.checkpoint = ck
        self.x_norm: MinMaxNormalizer = ck.x_norm
        self.y_norm: MinMaxNormalizer = ck.y_norm
        self.backend = backend
        self.margin = float(options.get("margin", 0.5))
        self.clip = options.get("clip", True)
        threads = options.get("threads", 1)
        onnx_path = options.get("onnx_path")
        # the force ablation's held torques (Nm) and what they are; None plays the torques as they come
        self.held: F64 | None = None
        self.held_from = ""
        if options.get("hold_torque", False):
            self.held, self.held_from = held_torque(self.x_norm)
        a, b = self.x_norm.bounds
        self.out_of_range_count = 0
        self.steps = 0
        self._warned = False
        n_in = ck.model_cfg.input_size
        self._xn = np.zeros(n_in, dtype=np.float32)
        # Preallocated buffers and the normaliser folded into scale/offset, for a lean step().
        self._x = np.zeros(n_in, dtype=np.float64)
        self._u = np.zeros(n_in, dtype=np.float64)
        self._tmp = np.zeros(n_in, dtype=np.float64)
        self._ok = np.zeros(n_in, dtype=bool)
        centre = 0.5 * (a + b)
        self._in_centre = centre
        self._in_scale = (b - a) / (self.x_norm.hi - self.x_norm.lo)
        self._in_offset = a - self.x_norm.lo * self._in_scale - centre
        self._in_bound = 0.5 * (b - a) + self.margin
        ya, yb = self.y_norm.bounds
        self._out_scale = (self.y_norm.hi - self.y_norm.lo) / (yb - ya)
        self._out_offset = self.y_norm.lo - ya * self._out_scale
        self._deferred_fast = deferred and backend == "fast"
        self._offset = ck.data_cfg.target == "offset"
        if backend == "torch":
            # Process-wide: one thread is fastest for a batch-1 step and keeps the control loop's core free.
            torch.set_num_threads(threads)
            self._step: _TorchStep | _FastStep | _OnnxStep = _TorchStep(ck.model)
        elif backend == "fast":
            self._step = _FastStep(ck.model)
        elif backend == "onnx":
            self._step = _OnnxStep(ck.model, Path(onnx_path) if onnx_path else None, threads)
        else:
            raise LearningError(f"unknown policy backend {backend!r}; choose torch, fast or onnx")

    @classmethod
    def load(cls, path: Path | str, backend: Backend = "fast", **options: Unpack[PolicyOptions]) -> Policy:
        """The policy of a checkpoint file, or of a training folder (its best.pt).

        :param path: a checkpoint (.pt) or a folder holding best.pt.
        :param backend: as for Policy.
        :param options: as for Policy (PolicyOptions).
        :returns: the policy, its LSTM state zero.
        :raises LearningError: the checkpoint is missing, unreadable or of another schema; or as for Policy.
        """
        return cls(load_checkpoint(path), backend, **options)

    def prepare_next(self) -> None:
        """Deferred mode: compute the recurrent half of the next step now, in the loop's idle time after step().

        Without this call the next step() does it first, so results are identical either way; only where the time
        is spent changes. A no-op for other modes.
        """
        if isinstance(self._step, _FastStep):
            self._step.prepare_next()

    def reset(self) -> None:
        """Zero (h, c): call at the start of each autonomous run."""
        self._step.reset()
        self.steps = 0

    def step(self, theta_s: npt.ArrayLike, dtheta_s: npt.ArrayLike, tau_s: npt.ArrayLike) -> tuple[F64, F64, F64]:
        """Slave (theta rad, dtheta rad/s, tau Nm), each (6,) -> (theta_m_hat, dtheta_m_hat, tau_m_hat), each (6,)."""
        x, u, tmp, ok = self._x, self._u, self._tmp, self._ok
        try:
            x[0:6] = theta_s
            x[6:12] = dtheta_s
            x[12:18] = tau_s
        except ValueError:
            raise LearningError("policy inputs must be three arrays of 6 values (theta, dtheta, tau)") from None
        if self.held is not None:
            x[TORQUE_INPUTS] = self.held
        # u = normalised input minus the centre of the range; one |u| <= bound test catches NaN (every comparison
        # with NaN is False) and out-of-range at once, so the common case costs a handful of vector operations.
        np.multiply(x, self._in_scale, out=u)
        u += self._in_offset
        np.abs(u, out=tmp)
        np.less_equal(tmp, self._in_bound, out=ok)
        if not ok.all():
            self._unusual_input(x, u)
        np.add(u, self._in_centre, out=self._xn, casting="same_kind")
        yn = self._step(self._xn, True) if self._deferred_fast else self._step(self._xn)
        y = yn * self._out_scale
        y += self._out_offset
        if self._offset:  # the network predicted theta_m - theta_s and dtheta_m - dtheta_s
            y[0:12] += x[0:12]
        if not np.isfinite(y).all():
            raise LearningError(f"policy output contains NaN or infinity at step {self.steps}")
        self.steps += 1
        return y[0:6], y[6:12], y[12:18]

    def _unusual_input(self, x: F64, u: F64) -> None:
        if not np.all(np.isfinite(x)):
            raise LearningError(f"policy input contains NaN or infinity at step {self.steps}")
        self.out_of_range_count += 1
        bad = np.abs(u) > self._in_bound
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"policy input channel(s) {np.flatnonzero(bad).tolist()} more than {self.margin} beyond the "
                f"training range at step {self.steps}" + ("; clipped" if self.clip else ""),
                RuntimeWarning,
                stacklevel=3,
            )
        if self.clip:
            np.clip(u, -self._in_bound, self._in_bound, out=u)
