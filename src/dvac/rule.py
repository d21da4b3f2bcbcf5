"""The stateful DVAC decision rule for a batch of independent environments (paper Algorithm 1, lines 7-11).

For each environment (row) b the rule keeps a rolling window W_b of the variance sequences V(0..H-1)
of that row's last ``window`` chunks. In adaptive mode the threshold is tau_b = mu + alpha * sigma of
all scalars in W_b (population standard deviation), computed BEFORE the current chunk joins the window,
exactly as Algorithm 1 orders it; when W_b is empty (first chunk of an episode) the current chunk's own
values serve as the window. In fixed mode tau is a given positive number.

Variances arrive as NumPy, torch (any device) or JAX arrays of any float dtype. Each decision copies the
(b, H) variance to the host once (the decisions are needed there anyway: this is its only host sync,
zero-copy for NumPy and torch CPU) and decides in NumPy; the window is kept on the host, tagged with the
caller's framework so that feeding another one is refused. The window, mu, sigma and tau are kept in at
least float32 (16-bit inputs are widened exactly), so float16, bfloat16 and float32 inputs of the same
values decide alike; float64 chunks widen the window (never narrowed).
"""

from __future__ import annotations

import weakref
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np

from ._array import array_namespace, device, host_view, to_numpy
from ._validate import check_env_ids, is_int, is_real
from .maths import check_finite, check_real, half_dtype, lengths_host, namespace_of, threshold_host

__all__ = ["DVACConfig", "DVAC", "Decision"]


@dataclass(frozen=True)
class DVACConfig:
    """Hyper-parameters of DVAC. Defaults are the paper's (appendix "Additional Experimental Details")."""

    alpha: float = 2.0
    """Tolerance in window standard deviations: tau = mu + alpha * sigma. Used when ``tau`` is None."""
    tau: float | None = None
    """Fixed absolute threshold (> 0). None selects the scale-adaptive threshold."""
    tail: int = 5
    """L, the number of final clean estimates whose variance is measured (>= 2)."""
    window: int = 5
    """m, how many previous chunks' variance sequences the rolling window keeps per environment (>= 1)."""
    n_min: int = 1
    """Minimum executed actions per policy call (>= 1)."""
    n_max: int | None = None
    """Maximum executed actions per policy call; None means the chunk size H."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "conservative": {"alpha": 1.0},
        "permissive": {"alpha": 3.0},
    }

    def __post_init__(self) -> None:
        if self.tau is None:
            if not is_real(self.alpha) or not np.isfinite(self.alpha) or self.alpha < 0:
                raise ValueError(f"alpha must be a finite number >= 0, got alpha={self.alpha!r}")
        elif not is_real(self.tau) or not np.isfinite(self.tau) or self.tau <= 0:
            raise ValueError(f"tau must be a finite number > 0 (or None for the adaptive threshold), got tau={self.tau!r}")
        if not is_int(self.tail) or self.tail < 2:
            raise ValueError(f"tail must be an integer >= 2, got tail={self.tail!r}")
        if not is_int(self.window) or self.window < 1:
            raise ValueError(f"window must be an integer >= 1, got window={self.window!r}")
        if not is_int(self.n_min) or self.n_min < 1:
            raise ValueError(f"n_min must be an integer >= 1, got n_min={self.n_min!r}")
        if self.n_max is not None and (not is_int(self.n_max) or self.n_max < self.n_min):
            raise ValueError(f"n_max must be None or an integer >= n_min={self.n_min}, got n_max={self.n_max!r}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> DVACConfig:
        """A named preset ("paper", "conservative", "permissive") with optional field overrides."""
        if name not in cls.PRESETS:
            raise ValueError(f"preset must be one of {sorted(cls.PRESETS)}, got preset={name!r}")
        return cls(**{**cls.PRESETS[name], **overrides})

    @property
    def adaptive(self) -> bool:
        return self.tau is None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Decision:
    """One batch of decisions, on the host. All arrays have shape (b,), one entry per decided row."""

    n_exec: np.ndarray
    """Executed prefix length N_exec per row (int64)."""
    tau: np.ndarray
    """Threshold used per row (float64)."""
    v_total: np.ndarray
    """V_total = sum_k V(k) per row (float64), the paper's scalar diagnostic."""


def _empty_decision() -> Decision:
    """The decision of an empty batch (variance of shape (0, H)): int64 and float64 arrays of shape (0,)."""
    return Decision(n_exec=np.zeros(0, dtype=np.int64), tau=np.zeros(0), v_total=np.zeros(0))


class DVAC:
    """Batched, per-environment DVAC decision rule.

    Example::

        rule = dvac.DVAC(alpha=2.0)                  # paper defaults: L=5, m=5, N_min=1, N_max=H
        n_exec = rule.decide(variance)              # variance: (B, H) -> np.ndarray (B,) of ints
        rule.reset([3])                             # environment 3 starts a new episode
    """

    def __init__(
        self,
        alpha: float = 2.0,
        tau: float | None = None,
        tail: int = 5,
        window: int = 5,
        n_min: int = 1,
        n_max: int | None = None,
        *,
        num_envs: int | None = None,
    ) -> None:
        self.config = DVACConfig(alpha=alpha, tau=tau, tail=tail, window=window, n_min=n_min, n_max=n_max)
        if num_envs is not None and (not is_int(num_envs) or num_envs < 1):
            raise ValueError(f"num_envs must be None or an integer >= 1, got num_envs={num_envs!r}")
        self.num_envs: int | None = num_envs
        self._host: np.ndarray | None = None  # the window, (B, m, H) on the host, allocated at the first call
        self._kind: type | None = None  # array type of the chunks the window holds (framework check)
        self._xp: Any = None  # their Array API namespace and device (for the ``_window`` copy)
        self._device: Any = None
        self._all_rows: np.ndarray | None = None  # read-only arange(B): the rows of a whole-batch call
        self._counts = np.zeros(num_envs or 0, dtype=np.int64)  # valid sequences per row
        self._next = np.zeros(num_envs or 0, dtype=np.int64)  # ring-buffer slot to write next
        # Steady state: every row's window is full (``_full``), which enables _decide_steady's whole-batch
        # path; ``_steady_slot`` is the next slot when it is the same for every row (else None). Set only by
        # _push, cleared by reset and bind.
        self._full = False
        self._steady_slot: int | None = None
        self._steady: _Steady | None = None  # buffers and constants of _decide_steady, for the current window
        self._owner: weakref.ref | None = None  # the executor that bound the rule (see bind)

    @classmethod
    def from_config(cls, config: DVACConfig, *, num_envs: int | None = None) -> DVAC:
        return cls(**config.to_dict(), num_envs=num_envs)

    # Short aliases so a rule reads like the paper.
    alpha = property(lambda self: self.config.alpha)
    tau = property(lambda self: self.config.tau)
    tail = property(lambda self: self.config.tail)
    window = property(lambda self: self.config.window)
    n_min = property(lambda self: self.config.n_min)
    n_max = property(lambda self: self.config.n_max)

    def reset(self, env_ids: Any = None) -> None:
        """Forget the window of every row, or of the rows ``env_ids``: a new episode starts at its own scale.

        ``reset()`` of all rows drops the window entirely, so the next chunk may have another H, dtype or
        array framework.
        """
        if self.num_envs is None:
            if env_ids is not None:
                raise ValueError(f"env_ids={env_ids!r} given before the number of environments is known")
            return
        rows = self._rows(env_ids, None)
        self._full, self._steady_slot = False, None
        self._counts[rows] = 0
        self._next[rows] = 0
        if env_ids is None:
            self._host, self._kind, self._xp, self._device = None, None, None, None

    @property
    def _window(self) -> Any:
        """A copy of the window (B, m, H) in the caller's framework and device (None before the first chunk)."""
        if self._host is None:
            return None
        if self._kind is np.ndarray:
            return self._host.copy()
        return self._xp.asarray(self._host.copy(), device=self._device)

    def bind(self, num_envs: int, *, owner: Any = None) -> DVAC:
        """Fix the number of environments of a rule created without one (``DVAC(num_envs=None)``); returns self.

        Executors bind the user's own rule rather than a copy, so ``rule.reset()`` on it keeps working, and
        pass themselves as ``owner``: a rule holds one rolling window per environment id, so a second
        executor feeding the same rule would mix its chunks into the first one's windows. Binding to another
        owner while the first is alive is refused (held weakly: a discarded executor frees its rule).
        """
        current = None if self._owner is None else self._owner()
        if owner is not None and current is not None and current is not owner:
            raise ValueError(
                f"rule={self!r} is already bound to another {type(current).__name__}: both would feed one "
                "rolling window per environment; give each executor its own rule (a new dvac.DVAC(...), or "
                "pass a dvac.DVACConfig and each executor builds its own)"
            )
        if self.num_envs is None:
            if not is_int(num_envs) or num_envs < 1:
                raise ValueError(f"num_envs must be an integer >= 1, got num_envs={num_envs!r}")
            self.num_envs = int(num_envs)
            self._full, self._steady_slot = False, None
            self._counts = np.zeros(self.num_envs, dtype=np.int64)
            self._next = np.zeros(self.num_envs, dtype=np.int64)
        elif self.num_envs != num_envs:
            raise ValueError(f"rule was built for num_envs={self.num_envs}, got num_envs={num_envs}")
        if owner is not None:
            self._owner = weakref.ref(owner)
        return self

    def __getstate__(self) -> dict[str, Any]:
        # A weak reference cannot be pickled: a copied or unpickled rule is owned by no executor until bound.
        state = self.__dict__.copy()
        state["_owner"] = None
        # The steady-state buffers hold views of the window, which a copy would turn into separate arrays
        # (writes to them would miss the copied window): the copy rebuilds its own.
        state["_steady"] = None
        return state

    def decide(self, variance: Any, env_ids: Any = None) -> np.ndarray:
        """N_exec per row. ``variance``: (b, H), rows of ``env_ids`` (default: all B). Returns int64 (b,)."""
        if env_ids is None and self._full:
            n_exec = self._decide_steady(variance)
            if n_exec is not None:
                return n_exec
        return self._decide(variance, env_ids, detailed=False).n_exec

    def _decide_steady(self, variance: Any) -> np.ndarray | None:
        """:meth:`decide` of the whole batch once every window is full, or None where it does not apply.

        The same float operations as the general path in the same order (tests compare the bits), in
        place on buffers the rule keeps, without its per-call checks of what cannot have changed since:
        it applies only to NumPy or CPU-torch variances of exactly the window's (B, H), dtype and framework.
        """
        window = self._host
        kind = type(variance)
        if kind is not self._kind:
            return None
        host = variance if kind is np.ndarray else host_view(variance)
        steady = self._steady
        if steady is None or steady.window is not window:
            steady = self._steady = _Steady(window, self.alpha, self.n_min, self.n_max)
        if host is None or host.dtype is not window.dtype or host.shape != steady.shape:
            return None
        if steady.bits is None:  # an integer (or strided) window: the general path forms its float mean and deviations
            return None
        # Every finite value >= +0.0 has its bit pattern below +inf's, read as an unsigned integer; NaN,
        # infinities and negatives (-0.0 too, which the full check accepts) at or above it: one reduction.
        if not _max(host.view(steady.bits), axis=None) < steady.inf_bits:
            if not (host.min() >= 0 and host.max() < np.inf):
                check_finite(host, non_negative=True)  # raises, naming the first bad entry
        # tau = mu + alpha * sigma over the full windows (the steady-state formula of _adaptive_tau), on the
        # (B, m*H) view of the window: the same sums of each row's m*H values as over axes (1, 2)
        mu, sigma, n_values = steady.mu, steady.sigma, steady.n_values
        np.add.reduce(steady.flat, axis=1, out=mu)
        np.divide(mu, n_values, out=mu)
        dev = np.subtract(steady.flat, steady.mu_column, out=steady.scratch)
        np.square(dev, out=dev)
        np.add.reduce(dev, axis=1, out=sigma)
        np.divide(sigma, n_values, out=sigma)
        np.sqrt(sigma, out=sigma)
        np.multiply(sigma, steady.alpha, out=sigma)
        np.add(mu, sigma, out=sigma)
        # N_exec as lengths_host computes it (argmax of V > tau, with a sentinel True at H, then clamped)
        np.greater(host, steady.tau, out=steady.high_part)
        n_exec = steady.high.argmax(axis=1)
        np.maximum(n_exec, steady.n_min, out=n_exec)
        if steady.n_max is not None:  # argmax <= H already: a cap of H changes nothing
            np.minimum(n_exec, steady.n_max, out=n_exec)
        # the chunk joins the window: in the one slot every row writes next, or row by row
        slot = self._steady_slot
        if slot is None:
            window[self._rows(None, window.shape[0]), self._next] = host
            self._next += 1
            self._next %= window.shape[1]
        else:
            steady.slots[slot][...] = host  # one dtype: a plain copy (np.copyto adds a Python wrapper)
            slot = (slot + 1) % window.shape[1]
            self._next.fill(slot)
            self._steady_slot = slot
        return n_exec if n_exec.dtype is _INT64 else n_exec.astype(np.int64)

    def decide_detailed(self, variance: Any, env_ids: Any = None) -> Decision:
        """Like :meth:`decide`, also returning tau and V_total per row (host copies, for recording)."""
        return self._decide(variance, env_ids, detailed=True)

    def _decide(self, variance: Any, env_ids: Any, *, detailed: bool) -> Decision:
        host = self._host_variance(variance)  # validated, at least float32, on the host: the one sync
        b, horizon = host.shape
        if self._host is not None and self._host.dtype == np.float64 and host.dtype != np.float64:
            host = host.astype(np.float64)  # decide in the window's (wider) precision
        n_max = horizon if self.n_max is None else self.n_max
        if self.n_min > horizon:  # refused like n_max > H rather than clamped to H in silence
            raise ValueError(f"n_min must be <= the chunk size H={horizon}, got n_min={self.n_min}")
        if n_max > horizon:
            raise ValueError(f"n_max must be <= the chunk size H={horizon}, got n_max={n_max}")
        if self._host is not None and self._host.shape[2] != horizon:
            raise ValueError(
                f"variance has H={horizon} but earlier chunks had H={self._host.shape[2]}; "
                "reset() the rule (all environments) first"
            )
        if self.num_envs is None:
            if env_ids is not None:
                raise ValueError("env_ids needs num_envs: pass DVAC(..., num_envs=B) or decide on the full batch first")
            if b == 0:  # decides nothing, and a batch of no rows fixes no number of environments
                return _empty_decision()
            self.num_envs = b
            self._counts = np.zeros(b, dtype=np.int64)
            self._next = np.zeros(b, dtype=np.int64)
        if b == 0:  # no row decides: the windows stay as they are (env_ids, if given, must name no row)
            if env_ids is not None:
                self._rows(env_ids, 0)
            return _empty_decision()
        rows = self._rows(env_ids, b)

        if self.config.adaptive:
            tau = self._adaptive_tau(host, rows)
        else:
            tau = np.full((b,), float(self.tau), dtype=host.dtype)
        n_exec = lengths_host(host, tau, self.n_min, n_max)
        self._push(host, rows, variance)
        if not detailed:
            return Decision(n_exec=n_exec, tau=np.empty(0), v_total=np.empty(0))
        return Decision(
            n_exec=n_exec,
            tau=tau.astype(np.float64),
            v_total=np.sum(host, axis=-1).astype(np.float64),
        )

    def _host_variance(self, variance: Any) -> np.ndarray:
        """Check ``variance`` once and return it on the host, widened to at least float32."""
        if not isinstance(variance, np.ndarray):
            try:
                namespace_of(variance)
            except TypeError as err:
                raise ValueError(
                    f"variance must be a NumPy, torch or JAX array of shape (B, H), got {type(variance).__name__}"
                ) from err
        if variance.ndim != 2:
            raise ValueError(f"variance must have shape (B, H), got variance.shape={tuple(variance.shape)}")
        if variance.shape[1] < 1:
            raise ValueError(f"variance must have H >= 1 future indices, got variance.shape={tuple(variance.shape)}")
        host = host_view(variance)
        if host is None:
            host = to_numpy(variance)
        if half_dtype(host.dtype):
            host = host.astype(np.float32)  # exact: every 16-bit float is a float32
        check_real(host, "variance")  # a bool array would pass as variances of 0 and 1
        # min >= 0 rules out NaN (which compares False) and negatives; max < inf then rules out +inf.
        # An empty batch has no value to check (and min() of no values raises).
        if host.shape[0] and not (host.min() >= 0 and host.max() < np.inf):
            check_finite(host, non_negative=True)  # raises, naming the first bad entry
        if self._kind is not None and not _same_framework(self._kind, type(variance)):
            raise ValueError(
                f"variance is a {type(variance).__module__}.{type(variance).__name__} but the rule's window holds "
                f"{self._kind.__module__}.{self._kind.__name__} arrays: feed one framework, "
                "or reset() the rule before switching"
            )
        return host

    def _adaptive_tau(self, variance: np.ndarray, rows: np.ndarray) -> np.ndarray:
        b, horizon = variance.shape
        whole = rows is self._all_rows
        counts = self._counts if whole else self._counts[rows]
        m = self.window
        if self._host is not None and self._host.dtype == variance.dtype and counts.min() == m:
            # Steady state: every decided row has a full window, so the masks of threshold_host are all
            # ones and drop out (x * 1.0 and where(True, x, 0) are exact): the same bits, fewer operations.
            window = self._host if whole else self._host[rows]
            n_values = float(m * horizon)
            mu = np.add.reduce(window, axis=(1, 2)) / n_values
            dev = window - mu[:, None, None]
            return mu + self.alpha * np.sqrt(np.add.reduce(dev**2, axis=(1, 2)) / n_values)
        current = np.broadcast_to(variance[:, None, :], (b, self.window, horizon))
        if self._host is None:
            window = current
        else:
            window = np.take(self._host, rows, axis=0)
            if window.dtype != variance.dtype:  # a float32 chunk joining a float64 window was widened above
                window = window.astype(variance.dtype)
        window = np.where((counts == 0)[:, None, None], current, window)
        return threshold_host(window, np.maximum(counts, 1), self.alpha)

    def _push(self, variance: np.ndarray, rows: np.ndarray, original: Any) -> None:
        """Add each decided row's sequence to its window (ring buffer; order is irrelevant to mu, sigma)."""
        if not self.config.adaptive:
            return
        b_all, m = self.num_envs, self.window
        horizon = variance.shape[1]
        if self._host is None or self._host.dtype != variance.dtype:
            # a float64 chunk after float32 ones widens the window (exactly); never narrows it
            old = self._host
            self._host = np.zeros((b_all, m, horizon), dtype=variance.dtype)
            if old is not None:
                self._host = self._host + old.astype(variance.dtype)
        if self._kind is None:
            self._kind = type(original)
            if not isinstance(original, np.ndarray):
                self._xp, self._device = array_namespace(original), device(original)
        if rows is self._all_rows:  # the whole batch, in order: whole-array updates, no gathers
            self._host[rows, self._next] = variance
            self._next += 1
            self._next %= m
            np.minimum(self._counts + 1, m, out=self._counts)
        else:
            self._host[rows, self._next[rows]] = variance
            self._next[rows] = (self._next[rows] + 1) % m
            self._counts[rows] = np.minimum(self._counts[rows] + 1, m)
        self._full = bool(self._counts.min() == m)
        self._steady_slot = int(self._next[0]) if self._full and (self._next == self._next[0]).all() else None

    def _rows(self, env_ids: Any, batch: int | None) -> np.ndarray:
        total = self.num_envs
        if env_ids is None:
            if batch is not None and batch != total:
                raise ValueError(f"variance has a batch of {batch} rows but the rule holds num_envs={total}; pass env_ids")
            if self._all_rows is None or len(self._all_rows) != total:
                self._all_rows = np.arange(total)
                self._all_rows.flags.writeable = False
            return self._all_rows  # one shared array: ``rows is self._all_rows`` marks the whole batch
        rows = check_env_ids(env_ids, total)
        if batch is not None and batch != len(rows):
            raise ValueError(f"variance has {batch} rows but env_ids names {len(rows)}: env_ids={rows.tolist()}")
        return rows

    def __repr__(self) -> str:
        c = self.config
        mode = f"tau={c.tau}" if c.tau is not None else f"alpha={c.alpha}"
        return f"DVAC({mode}, tail={c.tail}, window={c.window}, n_min={c.n_min}, n_max={c.n_max}, num_envs={self.num_envs})"


_INT64 = np.dtype(np.int64)
_max = np.maximum.reduce  # ndarray.max without its Python-level wrapper


class _Steady:
    """What :meth:`DVAC._decide_steady` needs for one window array, made once: its scratch buffers (never
    handed out), their views and the rule's constants in the forms the ufuncs take."""

    def __init__(self, window: np.ndarray, alpha: float, n_min: int, n_max: int | None) -> None:
        b, m, horizon = window.shape
        self.window = window  # the window these buffers fit (a new window array makes a new _Steady)
        self.shape = (b, horizon)  # the variances it takes
        # the unsigned integer type of the float's bits, for the finite check; None: not a float window, or
        # not a C-contiguous one (the (B, m*H) view below would be a copy, which the window's writes miss):
        # the general path decides
        floats = window.dtype in (np.float32, np.float64) and window.flags.c_contiguous
        self.bits = np.dtype(f"u{window.dtype.itemsize}") if floats else None
        if self.bits is None:
            return
        self.flat = window.reshape(b, m * horizon)  # a view of the C-contiguous window
        self.scratch = np.empty_like(self.flat)  # (B, m*H) deviations
        self.mu = np.empty(b, dtype=window.dtype)
        self.mu_column = self.mu.reshape(b, 1)  # views, against the (B, m*H) window and V (B, H)
        self.sigma = np.empty(b, dtype=window.dtype)  # becomes tau in place
        self.tau = self.sigma.reshape(b, 1)
        self.high = np.empty((b, horizon + 1), dtype=bool)  # V > tau, and a sentinel True at index H
        self.high[:, horizon] = True  # "no high index" reads as H (as lengths_host)
        self.high_part = self.high[:, :horizon]
        self.slots = [window[:, j] for j in range(m)]  # the views the whole batch writes in turn
        # The constants as 0-d arrays (NumPy converts a Python scalar on every call): each of the dtype the
        # scalar itself would take against the window (NumPy's promotion of a Python float is to the
        # window's dtype, of a NumPy float64 to float64), so the products and quotients keep their bits.
        self.n_values = _operand(float(m * horizon), window.dtype)
        self.alpha = _operand(alpha, window.dtype)
        self.n_min = _operand(int(n_min), np.dtype(np.intp))
        self.n_max = None if n_max is None or n_max >= horizon else _operand(int(n_max), np.dtype(np.intp))
        self.inf_bits = np.array(np.inf, dtype=window.dtype).view(self.bits)[()]


def _operand(value: Any, dtype: np.dtype) -> np.ndarray:
    """``value`` as a read-only 0-d array of the dtype NumPy gives ``value`` against an array of ``dtype``."""
    operand = np.asarray(value, dtype=np.result_type(dtype, value))
    operand.flags.writeable = False
    return operand


def _same_framework(a: type, b: type) -> bool:
    """Whether two array types come from the same library (their top-level module)."""
    return a is b or a.__module__.split(".")[0] == b.__module__.split(".")[0]
