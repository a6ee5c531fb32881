"""The wire format of the messages in `messages.py`: msgpack maps, checked on the way in.

A message is one map: the header keys `schema` (its version) and `kind`, then the
message's fields under their own names. The run is not in the body: every key of a run
starts with `cpso/<run_id>/`, and a subscriber hears its own run's keys only. So a
message has the same size in every run and runtime (`wire_size`), which the bandwidth
model of the links depends on. Float and int arrays travel as [dtype, shape,
raw little-endian bytes] ('<f8', '<i8'); scalars as msgpack floats, ints and bools.
Encoding and decoding are derived from each field's spec. Decoding untrusted bytes
checks size, types, shapes, finiteness and bounds, and that the message is on its own
key; any failure raises DecodeError. No pickle.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import fields, replace
from typing import Callable

import msgpack
import numpy as np
from numba import njit

from broker_free_sim.messages import KINDS, SCHEMA_VERSION, Best, Bool, Floats, Int, Ints, Plan, Pose, Real
from broker_free_sim.validation import LIMITS

MAX_MESSAGE_BYTES = LIMITS.message_bytes  # the limits are declared in validation.LIMITS
MAX_ARRAY_LEN = LIMITS.array_len
_HEADER = ("schema", "kind")
_F8, _I8 = "<f8", "<i8"  # the wire's dtypes: every float array, every int array
_F8_DTYPE, _I8_DTYPE = np.dtype(_F8), np.dtype(_I8)
_NATIVE = {_F8: np.dtype(np.float64), _I8: np.dtype(np.int64)}
_I64_MAX = 2**63 - 1
_BOUND_TOL = 1e-9  # slack on the plan and input bounds: a clipped value may sit a rounding error outside
_MAX_STR = LIMITS.string  # kinds, dtype strings and keys are short
_KIND_OF = {cls: kind for kind, cls in KINDS.items()}


class DecodeError(ValueError):
    """Bytes that are not a valid message of this schema."""


# ---------------------------------------------------------------- encoding


def _farr(a) -> list:
    """A float array as [dtype, shape, little-endian bytes]."""
    if type(a) is not np.ndarray or a.dtype is not _F8_DTYPE:
        a = np.asarray(a)
        if a.dtype != _F8_DTYPE:
            a = a.astype(_F8_DTYPE, casting="safe")
    return [_F8, a.shape, a.tobytes()]


def _iarr(a) -> list:
    """An int (or bool) array as [dtype, shape, little-endian int64 bytes]."""
    a = np.asarray(a)
    if a.dtype != _I8_DTYPE:  # bool and narrower ints only (an empty [] is float64): a float array is a bug
        a = a.astype(_I8_DTYPE, casting="safe" if a.size else "unsafe")
    return [_I8, a.shape, a.tobytes()]


_ENCODE = {Int: int, Real: float, Bool: bool, Floats: _farr, Pose: _farr, Plan: _farr, Ints: _iarr}
_FIELDS = {cls: tuple((f.name, f.metadata["spec"]) for f in fields(cls)) for cls in KINDS.values()}
_ENCODERS = {cls: tuple((name, _ENCODE[type(s)]) for name, s in specs) for cls, specs in _FIELDS.items()}
assert not {name for specs in _FIELDS.values() for name, _ in specs} & set(_HEADER), "a field named like a header key"
# no map in the schema has more keys, no list more items (arrays travel as bin)
_MAX_CONTAINER = max(len(specs) for specs in _FIELDS.values()) + len(_HEADER)
# msgpack's own limits, as the limits they are
_UNPACK_LIMITS = {"max_str_len": "string", "max_bin_len": "message_bytes"}


def encode(msg) -> bytes:
    """msgpack bytes of a message: the header, then its fields by name.

    Encoding trusts its caller: it converts types but checks no bounds (decoding does).
    """
    encoders = _ENCODERS.get(type(msg))
    if encoders is None:
        raise TypeError(f"cannot encode a {type(msg).__name__}: not one of {', '.join(KINDS)}")
    d = {"schema": SCHEMA_VERSION, "kind": _KIND_OF[type(msg)]}
    for name, conv in encoders:
        d[name] = conv(getattr(msg, name))
    return msgpack.packb(d)


@njit(cache=True)
def uint_size(n):
    """The bytes msgpack writes a non-negative int in (compiled: a team's in-memory links
    charge their bests' sizes in a kernel, agents/team.py)."""
    return 1 if n < 128 else 2 if n < 256 else 3 if n < 65536 else 5 if n < 4294967296 else 9


_uint_size = uint_size.py_func  # the same rule from Python, without a call into numba


def best_size_base(plan_len: int) -> int:
    """wire_size of a Best with a plan of `plan_len` less the sizes of its ints (robot,
    tick, generation, seq): what every best of the run costs besides them."""
    probe = Best(0, 0, 0, np.zeros(3), np.zeros(plan_len), 0.0, False, 0)
    return wire_size(probe) - 4


_INT_FIELDS = {cls: tuple(name for name, s in specs if type(s) is Int) for cls, specs in _FIELDS.items()}
_ARRAY_FIELDS = {cls: tuple(name for name, s in specs if type(s) in (Floats, Ints, Pose, Plan))
                 for cls, specs in _FIELDS.items()}
_SIZE_BASE: dict = {}


def wire_size(msg) -> int:
    """len(encode(msg)), without encoding it: the size on the wire that the links' bandwidth
    model charges. Messages of one kind whose arrays have the same shapes differ in size only
    by their ints (msgpack writes an int in 1 to 9 bytes; a float always in 9, a bool in 1)."""
    cls = type(msg)
    if cls is Best:  # the hot path: hundreds of bests a control step
        base = _SIZE_BASE.get(len(msg.plan))
        if base is not None:
            u = _uint_size
            return base + u(msg.robot) + u(msg.tick) + u(msg.generation) + u(msg.seq)
    ints = _INT_FIELDS[cls]
    key = (cls, *[getattr(msg, name).shape for name in _ARRAY_FIELDS[cls]])
    base = _SIZE_BASE.get(key)
    if base is None:
        base = _SIZE_BASE[key] = len(encode(replace(msg, **dict.fromkeys(ints, 0)))) - len(ints)
        if cls is Best and msg.pose.shape == (3,):
            _SIZE_BASE[len(msg.plan)] = base
    return base + sum([_uint_size(getattr(msg, name)) for name in ints])


# ---------------------------------------------------------------- decoding


def _show(x) -> str:
    """A short repr of an untrusted value, for an error reason."""
    r = repr(x)
    return r if len(r) <= 40 else r[:37] + "..."


def _reject_ext(code, data):
    raise DecodeError(f"msgpack ext type {code} not allowed")


def _f8_vector(x, n: int) -> np.ndarray | None:
    """The hot path of array decoding: a well-formed float vector of length n, else None."""
    if type(x) is list and len(x) == 3:
        dt, dims, buf = x
        if (dt == _F8 and type(dims) is list and len(dims) == 1 and type(dims[0]) is int and dims[0] == n
                and type(buf) is bytes and len(buf) == 8 * n):
            return np.frombuffer(buf, _F8_DTYPE).astype(np.float64)
    return None


def _array(x, name: str, dtype: str, shape: tuple) -> np.ndarray:
    """A writable native copy of an array triple of `dtype`; shape entries are ints, or
    (None, max, limit) for any length up to max, the value of that limit."""
    if type(x) is not list or len(x) != 3:
        raise DecodeError(f"{name}: not a [dtype, shape, bytes] array")
    dt, dims, buf = x
    if type(dt) is not str or dt != dtype:
        raise DecodeError(f"{name}: dtype {_show(dt)} not allowed, expected {dtype!r}")
    if type(dims) is not list or len(dims) != len(shape):
        raise DecodeError(f"{name}: shape {_show(dims)}, expected {len(shape)} dimension(s)")
    n = 1
    for got, want in zip(dims, shape):
        ok = type(got) is int and (0 <= got <= want[1] if type(want) is tuple else got == want)
        if not ok:
            shown = tuple(f"<={w[1]} ({w[2]})" if type(w) is tuple else w for w in shape)
            raise DecodeError(f"{name}: shape {_show(dims)} does not match {shown}")
        n *= got
    if type(buf) is not bytes:
        raise DecodeError(f"{name}: data is a {type(buf).__name__}, not bytes")
    wire = _F8_DTYPE if dtype == _F8 else _I8_DTYPE
    if len(buf) != n * wire.itemsize:
        raise DecodeError(f"{name}: {len(buf)} bytes of data for shape {dims}")
    a = np.frombuffer(buf, wire).astype(_NATIVE[dtype])  # a copy: writable, and native for numba
    return a if len(shape) == 1 else a.reshape(dims)


class Decoder:
    """Validates untrusted bytes into messages, against one run's limits.

    Every failure raises DecodeError with a short reason; a message that decodes is safe to
    apply: robot ids in range, on the key of its kind and robot, arrays of the
    expected dtype and shape, finite where they must be, plans and inputs within bounds.
    """

    def __init__(self, robots: int, plan_len: int, generations: int, particles: int,
                 v_max: float, omega_max: float, neighbours=None):
        """neighbours: each robot's neighbour ids (default: every other robot)."""
        if not (robots >= 1 and plan_len >= 2 and plan_len % 2 == 0
                and generations >= 1 and particles >= 1 and v_max > 0 and omega_max > 0):
            raise ValueError("Decoder limits: robots, generations, particles >= 1; an even "
                             f"plan_len >= 2; positive bounds; got {robots}, {plan_len}, "
                             f"{generations}, {particles}, {v_max}, {omega_max}")
        for name, value in (("robots", robots), ("horizon", plan_len // 2 + 1), ("generations", generations),
                            ("particles", particles)):
            if value > getattr(LIMITS, name):
                raise ValueError(f"Decoder limits: {name} {value} exceeds {LIMITS.text(name)}")
        if neighbours is None:
            neighbours = tuple(tuple(i for i in range(robots) if i != j) for j in range(robots))
        self.neighbour_counts = [len(n) for n in neighbours]
        self.robots, self.plan_len, self.generations, self.particles = int(robots), int(plan_len), \
            int(generations), int(particles)
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        self.limits = {"robots": self.robots, "plan_len": self.plan_len, "horizon": self.plan_len // 2 + 1,
                       "links": sum(self.neighbour_counts), "generations": self.generations,
                       "particles": self.particles, "v_max": self.v_max, "omega_max": self.omega_max}
        self._fields = {kind: tuple((name, self._checker(name, s)) for name, s in _FIELDS[cls])
                        for kind, cls in KINDS.items()}
        self._keys = {kind: frozenset(_HEADER + tuple(name for name, _ in _FIELDS[cls])) for kind, cls in KINDS.items()}
        # the bus key each message travels on, as its key() gives it
        self._own_keys = {kind: ([f"{cls.TOPIC}/{j}" for j in range(self.robots)] if "robot" in self._keys[kind]
                                 else cls.TOPIC) for kind, cls in KINDS.items()}

    @classmethod
    def for_scenario(cls, scenario) -> "Decoder":
        mpc, sw = scenario.mpc, scenario.swarm
        return cls(scenario.robots, 2 * (mpc.horizon - 1), scenario.rounds, sw.particles,
                   mpc.v_max, mpc.omega_max, scenario.neighbours)

    def decode(self, data, key: str | None = None):
        """The message in `data`, or DecodeError saying what is wrong with it. With `key`
        (run-relative, e.g. 'best/2'), the message must be the one that key carries."""
        try:
            return self._decode(data, key)
        except DecodeError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, OverflowError, msgpack.UnpackException) as e:
            hit = next((limit for key, limit in _UNPACK_LIMITS.items() if key in str(e)), None)
            if hit is not None:
                raise DecodeError(f"undecodable: {_show(str(e))}: over {LIMITS.text(hit)}") from None
            raise DecodeError(f"undecodable: {type(e).__name__}: {_show(str(e))}") from None

    def try_decode(self, data, rejects: "RejectLog", key: str = ""):
        """The message, or None after counting the rejection in `rejects`."""
        try:
            return self.decode(data, key or None)
        except DecodeError as e:
            rejects.reject(str(e), key)
            return None

    def _decode(self, data, key):
        size = len(data) if type(data) is bytes else memoryview(data).nbytes
        if size > MAX_MESSAGE_BYTES:
            raise DecodeError(f"message of {size} bytes exceeds {LIMITS.text('message_bytes')}")
        d = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_reject_ext, max_ext_len=0,
                            max_str_len=_MAX_STR, max_bin_len=MAX_MESSAGE_BYTES,
                            max_array_len=_MAX_CONTAINER, max_map_len=_MAX_CONTAINER)
        if type(d) is not dict:
            raise DecodeError(f"not a map but a {type(d).__name__}")
        v = d.get("schema")
        if type(v) is not int or v != SCHEMA_VERSION:
            raise DecodeError(f"schema version {_show(v)}, expected {SCHEMA_VERSION}")
        kind = d.get("kind")
        if type(kind) is not str or kind not in self._keys:
            raise DecodeError(f"unknown kind {_show(kind)}")
        if d.keys() != self._keys[kind]:
            extra, missing = sorted(map(str, d.keys() - self._keys[kind])), sorted(self._keys[kind] - d.keys())
            raise DecodeError(f"{kind}: extra keys {_show(extra)}, missing keys {missing}")
        done = {}
        for name, check in self._fields[kind]:
            done[name] = check(d[name], done)
        if key is not None:
            own = self._own_keys[kind]
            own = own[done["robot"]] if type(own) is list else own
            if key != own:
                raise DecodeError(f"a {kind} for {own!r} sent on {key!r}")
        return KINDS[kind](*done.values())  # positional: the fields' order

    # -- one checker per field, built from its spec --------------------------------
    def _checker(self, name: str, s) -> Callable:
        lim = self.limits
        if type(s) is Int:
            lo = s.lo
            if s.below:
                hi, allowed = lim[s.below] - 1, f"robot {{}} not in {lo}..{lim[s.below] - 1}"
            elif s.upto:
                hi, allowed = lim[s.upto], f"{{}} is not an int in [{lo}, {lim[s.upto]}]"
            else:
                hi, allowed = _I64_MAX, f"{{}} is not an int in [{lo}, 2^63)"

            def check(x, done):
                if type(x) is not int or not lo <= x <= hi:
                    raise DecodeError(f"{name}: " + allowed.format(_show(x)))
                return x
        elif type(s) is Real:
            bound = lim[s.bound] + _BOUND_TOL if s.bound else sys.float_info.max  # fails inf and NaN
            nonneg, nan_at_start, nan = s.nonneg, s.nan_at_start, s.nan
            limit_text = f" within +-{lim[s.bound]:g}" if s.bound else ""

            def check(x, done):
                if type(x) is not float or not (abs(x) <= bound and (x >= 0 or not nonneg)):
                    if type(x) is float and x != x and (nan or (nan_at_start and done.get("generation") == 0)):
                        return x
                    raise DecodeError(f"{name}: {_show(x)} is not a finite{' non-negative' if nonneg else ''} "
                                      f"float{limit_text}" + (" (NaN only at generation 0)" if nan_at_start else ""))
                return x
        elif type(s) is Bool:
            def check(x, done):
                if type(x) is not bool:
                    raise DecodeError(f"{name}: {_show(x)} is not a bool")
                return x
        elif type(s) is Pose:
            def check(x, done):
                a = _f8_vector(x, 3)
                if a is None:
                    a = _array(x, name, _F8, (3,))
                px, py, pt = a.tolist()  # three scalar checks beat a numpy reduction on the hot path
                if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pt)):
                    raise DecodeError(f"{name}: non-finite value")
                return a
        elif type(s) is Plan:
            n, half = lim["plan_len"], lim["plan_len"] // 2
            vl, wl = lim["v_max"] + _BOUND_TOL, lim["omega_max"] + _BOUND_TOL
            text = f"{name}: outside |v| <= {lim['v_max']:g}, |omega| <= {lim['omega_max']:g} or not finite"

            def check(x, done):
                a = _f8_vector(x, n)
                if a is None:
                    a = _array(x, name, _F8, (n,))
                vals = a.tolist()
                v, w = vals[:half], vals[half:]
                # min/max see every inf, and a NaN in first place; a NaN elsewhere makes the sum NaN.
                # (Cheaper than numpy reductions on 18 values.)
                total = sum(vals)
                if not (-vl <= min(v) and max(v) <= vl and -wl <= min(w) and max(w) <= wl and total == total):
                    raise DecodeError(text)
                return a
        else:  # Floats, Ints
            dims = s.shape
            is_float = type(s) is Floats

            def check(x, done):
                shape = tuple(self._dim(d, done) for d in dims)
                a = _array(x, name, _F8 if is_float else _I8, shape)
                if is_float:
                    if not (np.isfinite(a) | (np.isnan(a) if s.nan else False)).all():
                        raise DecodeError(f"{name}: non-finite value")
                    if s.nonneg and a.size and np.nanmin(a, initial=0.0) < 0:
                        raise DecodeError(f"{name}: a negative value")
                else:
                    if a.size and a.min() < s.lo:
                        raise DecodeError(f"{name}: a value below {s.lo}")
                    if s.hi is not None and a.size and a.max() > s.hi:
                        raise DecodeError(f"{name}: a value above {s.hi}")
                    if s.robot_ids:
                        ids = a.tolist()
                        if len(set(ids)) != len(ids) or not all(i < lim["robots"] and i != done["robot"]
                                                                for i in ids):
                            raise DecodeError(f"{name} {_show(ids)}: not distinct other robots in "
                                              f"0..{lim['robots'] - 1}")
                return a
        return check

    def _dim(self, d, done):
        """A shape entry of a spec for _array: an exact length, or (None, max, the limit's name)."""
        if d is None:
            return (None, MAX_ARRAY_LEN, "array_len")
        if type(d) is int:
            return d
        if d.startswith("<="):
            return (None, self.limits[d[2:]], d[2:])
        if d.startswith("="):
            return len(done[d[1:]])
        if d == "neighbours_of_robot":
            return self.neighbour_counts[done["robot"]]
        return self.limits[d]


    def largest(self) -> dict[str, int]:
        """Per kind, the bytes of its largest message under these limits: every array at its
        longest (an unsized list of robot ids: every other robot), every int at its widest.
        Arrays no limit of the run sizes (a tick's contacts) count empty: they are capped by
        `array_len` on their own."""
        out = {}
        for kind, cls in KINDS.items():
            done = {}
            for name, s in _FIELDS[cls]:
                if type(s) is Int:
                    done[name] = self.robots - 1 if s.below else self.limits[s.upto] if s.upto else _I64_MAX
                elif type(s) in (Real, Bool):
                    done[name] = False if type(s) is Bool else 0.0
                elif type(s) is Pose:
                    done[name] = np.zeros(3)
                elif type(s) is Plan:
                    done[name] = np.zeros(self.plan_len)
                else:
                    shape = []
                    for d in s.shape:
                        if d is None:
                            d = self.robots - 1 if getattr(s, "robot_ids", False) else 0
                        elif d == "neighbours_of_robot":
                            d = max(self.neighbour_counts)
                        else:
                            d = self._dim(d, done)
                        shape.append(d[1] if type(d) is tuple else d)
                    done[name] = np.zeros(shape, np.float64 if type(s) is Floats else np.int64)
            out[kind] = len(encode(cls(**done)))
        return out


class RejectLog:
    """Counts rejected messages; warns through `logging` at most once per `interval_s`.

    The first rejection warns at once; later ones within the interval are counted and
    reported, with the latest reason and the count per key, by the first rejection after
    it (or by `flush`). `by_key`: every rejection's count per key, since the start.
    """

    def __init__(self, logger: logging.Logger | None = None, interval_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.logger = logger or logging.getLogger(__name__)
        self.interval_s, self.clock = interval_s, clock
        self.count = 0  # all rejections
        self.pending = 0  # rejections not yet reported
        self.latest = ""
        self.by_key: dict[str, int] = {}
        self._pending_by_key: dict[str, int] = {}
        self._last_line: float | None = None

    def reject(self, reason: str, key: str = "") -> None:
        self.count += 1
        self.pending += 1
        self.latest = f"{key}: {reason}" if key else reason
        if len(self.by_key) < 4 * _MAX_CONTAINER or key in self.by_key:  # keys are a run's own: few; bounded anyway
            self.by_key[key] = self.by_key.get(key, 0) + 1
            self._pending_by_key[key] = self._pending_by_key.get(key, 0) + 1
        now = self.clock()
        if self._last_line is None or now - self._last_line >= self.interval_s:
            self._emit(now)

    def flush(self) -> None:
        """Report the rejections not reported yet (at shutdown)."""
        if self.pending:
            self._emit(self.clock())

    def _emit(self, now: float) -> None:
        keys = ", ".join(f"{k or '?'} {n}" for k, n in sorted(self._pending_by_key.items()))
        self.logger.warning("rejected %d message(s) since the last report (%d in all), by key: %s; latest: %s",
                            self.pending, self.count, keys, self.latest)
        self.pending, self._last_line, self._pending_by_key = 0, now, {}
