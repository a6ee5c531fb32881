"""The codec: exact round trips, and untrusted bytes either decode to a valid message or raise DecodeError."""

from __future__ import annotations

import logging
import math
import pickle
import re
import struct
from dataclasses import fields, replace

import msgpack
import numpy as np
import pytest

from broker_free_sim import messages as msgs
from broker_free_sim import scenario
from broker_free_sim.bus import LocalBus
from broker_free_sim.codec import MAX_MESSAGE_BYTES, DecodeError, Decoder, RejectLog, encode, wire_size
from broker_free_sim.messages import KINDS, Best, Control, TickRecord, State, Telemetry
from runtime.inprocess import InProcessRun

ROBOTS, PLAN_LEN, GENERATIONS, PARTICLES, V_MAX, OMEGA_MAX = 3, 18, 100, 100, 10.0, math.pi
NAN_PAYLOAD = struct.unpack("<d", struct.pack("<Q", 0x7FF8_0000_0000_BEEF))[0]  # a NaN with a payload


@pytest.fixture
def decoder():
    return Decoder(ROBOTS, PLAN_LEN, GENERATIONS, PARTICLES, V_MAX, OMEGA_MAX)


def a_plan(rng=None) -> np.ndarray:
    """A plan touching both bounds exactly, with a negative zero."""
    rng = rng or np.random.default_rng(1)
    h = PLAN_LEN // 2
    plan = np.concatenate([rng.uniform(-V_MAX, V_MAX, h), rng.uniform(-OMEGA_MAX, OMEGA_MAX, h)])
    plan[[0, 1, h, h + 1, 2]] = V_MAX, -V_MAX, OMEGA_MAX, -OMEGA_MAX, -0.0
    return plan


def messages() -> dict[str, object]:
    """One valid message of every kind, and the corner cases of each."""
    def i8(*x):
        return np.array(x, np.int64)

    return {
        "state": State(2, 7, 0.7, np.array([1.5, -0.0, math.pi])),
        "state_sensing": State(2, 7, 0.7, np.array([1.5, -0.0, math.pi]), i8(0),
                               np.array([[1.4, 0.1, -3.0, 0.25]])),
        "best_gen0_nan_cost": Best(1, 3, 0, np.array([0.0, 0.1, -0.2]), a_plan(), math.nan, False, 11),
        "best_last": Best(0, 3, GENERATIONS, np.array([0.0, 0.1, -0.2]), a_plan(), 0.0123, True, 2**40),
        "best_negative_zero_cost": Best(2, 0, 5, np.zeros(3), np.zeros(PLAN_LEN), -0.0),
        "control": Control(2, 9, V_MAX, -OMEGA_MAX, a_plan(), 3.25, predictions()),
        "telemetry": Telemetry(1, 4, np.array([3.0, 2.0, 1.5]), np.array([0.5, 0.25, -0.0]), 0.0125, 0.003,
                               sent=21, rejected=2, neighbours=i8(0, 2), received=i8(20, 19), dropped=i8(0, 1),
                               overflow=i8(1, 0), missed=i8(0, 1), bytes=i8(5640, 5362),
                               bytes_received=i8(5640, 5100), age=i8(0, -1),
                               endpoints=np.array([[0.1, 0.2], [-0.0, 5.0], [1e300, -1e-300]])),
        "telemetry_empty": Telemetry(0, 0, np.zeros(0), np.zeros(0), 0.0, 0.0),
        "record": TickRecord(12, 1.2, 0.007, 0.016, 0.25, np.array([0.0, 1e-3, math.nan, 2.0, -0.0, 5e-5]),
                           3e-4, math.nan, 0.0, 0.05, -0.01, i8(0, -1, 2).reshape(1, 3),
                           np.array([0.01, 0.0, 0.02]), np.array([1.0, 2.0, -0.5]),
                           np.arange(9.0).reshape(3, 3), np.array([[V_MAX, 0.5], [0.0, -OMEGA_MAX], [-0.0, 1e-3]]),
                           np.array([[V_MAX, 0.5], [0.2, -1.0], [0.0, 0.0]]), i8(0, 1, 0)),
    }


def predictions() -> np.ndarray:
    """Robot 2's predictions of its two neighbours over the horizon; the second no longer predicted."""
    p = np.random.default_rng(2).normal(size=(2, PLAN_LEN // 2 + 1, 2))
    p[1] = math.nan
    return p


def bits(x):
    """A value as comparable bits: arrays by dtype, shape and bytes; floats by their IEEE bits."""
    if isinstance(x, np.ndarray):
        return x.dtype.str, x.shape, x.tobytes()
    if type(x) is float:
        return struct.pack("<d", x)
    return type(x), x


def assert_identical(a, b):
    assert type(a) is type(b)
    for f in fields(a):
        assert bits(getattr(a, f.name)) == bits(getattr(b, f.name)), f.name


def raw_of(msg) -> dict:
    return msgpack.unpackb(encode(msg))


def pack(d) -> bytes:
    return msgpack.packb(d)


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", list(messages()))
def test_every_kind_round_trips_bit_for_bit(decoder, name):
    msg = messages()[name]
    out = decoder.decode(encode(msg), msg.key())
    assert_identical(out, msg)
    for f in fields(out):
        value = getattr(out, f.name)
        if isinstance(value, np.ndarray):  # numba reads them: writable, native, contiguous
            assert value.flags.writeable and value.flags.c_contiguous and value.dtype.isnative


def test_wire_keys_are_the_header_and_the_field_names():
    for msg in messages().values():
        h = raw_of(msg)
        assert list(h) == ["schema", "kind"] + [f.name for f in fields(msg)]
        assert (h["schema"], h["kind"]) == (msgs.SCHEMA_VERSION, type(msg).__name__.lower())
    best, state = messages()["best_last"], messages()["state"]
    h = raw_of(best)
    assert (h["robot"], h["tick"], h["generation"], h["seq"], h["final"]) == (0, 3, GENERATIONS, 2**40, True)
    assert raw_of(state)["pose"] == ["<f8", [3], state.pose.tobytes()]


def test_link_counts_are_telemetrys_counters():
    assert msgs.LINK_COUNTS == ("received", "dropped", "overflow", "missed", "bytes", "bytes_received")


def test_wire_size_is_the_encoded_length_of_every_message():
    rng = np.random.default_rng(5)
    for msg in messages().values():
        assert wire_size(msg) == len(encode(msg)), msg
    for _ in range(300):  # ints of every msgpack width, in each int field of a best
        robot, tick, gen, seq = (int(x) for x in rng.choice([0, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32,
                                                              2**40], 4))
        best = Best(min(robot, 2), tick, min(gen, GENERATIONS), np.zeros(3), a_plan(rng), 0.5, bool(seq % 2), seq)
        assert wire_size(best) == len(encode(best))


def test_a_message_must_come_on_its_own_key(decoder):
    data = encode(messages()["best_last"])  # robot 0's best
    assert decoder.decode(data, "best/0").robot == 0
    for key in ("best/1", "control/0", "state/0", "record"):
        with pytest.raises(DecodeError, match="sent on"):
            decoder.decode(data, key)
    assert decoder.decode(encode(messages()["record"]), "record").tick == 12
    with pytest.raises(DecodeError, match="sent on"):
        decoder.decode(encode(messages()["state"]), "state/1")  # robot 2's state


def test_nan_payload_and_signed_zero_survive(decoder):
    msg = Best(1, 3, 0, np.array([-0.0, 0.0, 1.0]), np.full(PLAN_LEN, -0.0), NAN_PAYLOAD)
    assert_identical(decoder.decode(encode(msg)), msg)


def test_encode_converts_numpy_scalars_lists_and_narrow_dtypes(decoder):
    msg = Telemetry(np.int64(1), np.int32(4), [1.0, 0.5], np.array([0.1, 0.2], np.float32), np.float64(0.01), 0.0,
                    neighbours=np.array([0], np.int32), received=[3], dropped=np.array([0], np.uint8),
                    overflow=np.array([False]), missed=[0], bytes=[270], bytes_received=np.array([270], np.int16),
                    age=[0])
    out = decoder.decode(encode(msg))
    assert out.robot == 1 and out.tick == 4 and out.best_cost.tolist() == [1.0, 0.5]
    assert out.spread.dtype == np.float64 and out.spread.tolist() == np.array([0.1, 0.2], np.float32).tolist()
    assert out.overflow.dtype == np.int64 and out.overflow.tolist() == [0]
    empty = decoder.decode(encode(replace(msg, neighbours=[], received=[], dropped=[], overflow=[], missed=[], bytes=[],
                                                 bytes_received=[], age=[])))
    assert empty.neighbours.dtype == np.int64 and empty.neighbours.shape == (0,)
    with pytest.raises(TypeError):  # a float array where ints belong is a bug, not a conversion
        encode(replace(msg, received=np.array([3.5])))
    with pytest.raises(TypeError):
        encode("not a message")


def test_decoder_for_scenario_takes_the_limits_of_the_scenario(paper):
    d = Decoder.for_scenario(paper)
    assert (d.robots, d.plan_len, d.generations, d.particles, d.v_max, d.omega_max) == (
        paper.robots, 2 * (paper.mpc.horizon - 1), paper.swarm.generations, paper.swarm.particles,
        paper.mpc.v_max, paper.mpc.omega_max)


def test_every_message_of_an_inprocess_run_decodes_to_itself():
    sc = scenario.load(None, {"duration": 0.5, "swarm.particles": 10, "swarm.generations": 5})
    bus, sent = LocalBus(), []
    bus.subscribe("**", sent.append)
    InProcessRun(sc, bus).run()
    decoder = Decoder.for_scenario(sc)
    assert {type(m) for m in sent} == set(KINDS.values())
    for m in sent:
        assert_identical(decoder.decode(encode(m), m.key()), m)


# ---------------------------------------------------------------- malformed input


def mutated(name: str, **changes) -> bytes:
    """A valid message of `messages()[name]` with header or body keys changed (None: removed)."""
    d = raw_of(messages()[name])
    for k, v in changes.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    return pack(d)


def array(dtype: str, shape, data: bytes) -> list:
    return [dtype, list(shape), data]


def f8(*x) -> bytes:
    return np.array(x, "<f8").tobytes()

GOOD = encode(messages()["best_last"])
PLAN = a_plan()


def nested_maps(depth: int) -> bytes:
    return b"\x81\xa1a" * depth + b"\xc0"  # {"a": {"a": ... None}}


MALFORMED = {
    "empty": (b"", "undecodable"),
    "truncated": (GOOD[:-1], "undecodable"),
    "truncated_header": (GOOD[:9], "undecodable"),
    "trailing_bytes": (GOOD + b"\x00", "undecodable"),
    "random_garbage": (np.random.default_rng(3).bytes(300), "undecodable"),
    "a_pickle": (pickle.dumps(messages()["best_last"]), "undecodable"),
    "not_bytes": ("a str", "undecodable"),
    "a_list": (pack([3, "best"]), "not a map"),
    "an_int": (pack(7), "not a map"),
    "extra_key": (mutated("best_last", extra=1), "extra keys"),
    "missing_key": (mutated("best_last", final=None), "missing keys"),
    "missing_kind": (mutated("best_last", kind=None), "unknown kind"),
    "unknown_kind": (mutated("best_last", kind="bestest"), "unknown kind"),
    "kind_not_a_str": (mutated("best_last", kind=1), "unknown kind"),
    "version_99": (mutated("best_last", schema=99), "schema version"),
    "version_1": (mutated("best_last", schema=1), "schema version"),
    "version_as_bool": (mutated("best_last", schema=True), "schema version"),
    "missing_version": (mutated("best_last", schema=None), "schema version"),
    "a_run_id_schema_2_had": (mutated("best_last", run="run-7f3a"), "extra keys"),
    "long_run_id": (mutated("best_last", run="r" * 10_000), "undecodable"),
    "robot_7_of_3": (mutated("best_last", robot=7), "robot 7"),
    "robot_negative": (mutated("control", robot=-1), "robot -1"),
    "robot_as_str": (mutated("control", robot="2"), "robot"),
    "state_robot_7_of_3": (mutated("state", robot=7), "robot 7"),
    "metrics_with_a_robot": (mutated("record", robot=0), "extra keys"),
    "negative_tick": (mutated("best_last", tick=-1), "tick"),
    "tick_beyond_int64": (mutated("best_last", tick=2**64 - 1), "tick"),
    "tick_as_float": (mutated("best_last", tick=3.0), "tick"),
    "tick_as_bool": (mutated("best_last", tick=True), "tick"),
    "robot_as_bool": (mutated("best_last", robot=True), "robot"),
    "generation_above_G": (mutated("best_last", generation=GENERATIONS + 1), "generation"),
    "generation_negative": (mutated("best_last", generation=-1), "generation"),
    "generation_on_a_control": (mutated("control", generation=1), "extra keys"),
    "negative_seq": (mutated("best_last", seq=-5), "seq"),
    "seq_on_a_state": (mutated("state", seq=1), "extra keys"),
    "final_as_int": (mutated("best_last", final=1), "final"),
    "cost_as_int": (mutated("best_last", cost=1), "cost"),
    "cost_nan_after_gen0": (mutated("best_last", cost=math.nan), "cost"),
    "cost_inf": (mutated("best_gen0_nan_cost", cost=math.inf), "cost"),
    "cost_negative": (mutated("best_last", cost=-1.0), "cost"),
    "dtype_f4": (mutated("best_last", pose=array("<f4", [3], np.zeros(3, "<f4").tobytes()
                                                 + bytes(12))), "dtype"),
    "dtype_f4_matching_length": (mutated("best_last", pose=array("<f4", [6], bytes(24))), "dtype"),
    "dtype_object": (mutated("best_last", pose=array("|O", [3], bytes(24))), "dtype"),
    "dtype_big_endian": (mutated("best_last", pose=array(">f8", [3], bytes(24))), "dtype"),
    "dtype_int_for_floats": (mutated("best_last", pose=array("<i8", [3], bytes(24))), "dtype"),
    "dtype_float_for_ints": (mutated("telemetry", age=array("<f8", [2], bytes(16))), "dtype"),
    "dtype_as_bytes": (mutated("best_last", pose=[b"<f8", [3], bytes(24)]), "dtype"),
    "shape_mismatch_plan": (mutated("best_last", plan=array("<f8", [17], PLAN[:17].tobytes())), "shape"),
    "shape_extra_dim": (mutated("best_last", pose=array("<f8", [3, 1], bytes(24))), "shape"),
    "shape_of_bools": (mutated("record", poses=array("<f8", [True, 3], bytes(24))), "shape"),
    "shape_not_a_list": (mutated("best_last", pose=["<f8", 3, bytes(24)]), "shape"),
    "shape_huge": (mutated("record", poses=array("<f8", [2**62, 0], b"")), "shape"),
    "slot_error_not_per_robot": (mutated("record", slot_error=array("<f8", [2], bytes(16))), "shape"),
    "poses_wrong_rows": (mutated("record", poses=array("<f8", [2, 3], bytes(48))), "shape"),
    "inputs_not_pairs": (mutated("record", inputs=array("<f8", [3, 3], bytes(72))), "shape"),
    "nan_in_inputs": (mutated("record", inputs=array("<f8", [3, 2], f8(0.0, 0.0, math.nan, 0.0, 0.0, 0.0))),
                      "non-finite"),
    "endpoints_not_pairs": (mutated("telemetry", endpoints=array("<f8", [3], bytes(24))), "shape"),
    "buffer_short": (mutated("best_last", plan=array("<f8", [18], PLAN.tobytes()[:-1])), "bytes of data for shape"),
    "buffer_long": (mutated("best_last", pose=array("<f8", [3], bytes(32))), "32 bytes of data for shape [3]"),
    "buffer_as_str": (mutated("best_last", pose=["<f8", [3], "x" * 24]), "not bytes"),
    "array_as_list_of_floats": (mutated("best_last", pose=[0.0, 0.0, 0.0]), "dtype"),
    "array_as_map": (mutated("best_last", pose={"dtype": "<f8"}), "not a [dtype"),
    "nan_in_pose": (mutated("best_last", pose=array("<f8", [3], f8(0.0, math.nan, 0.0))), "non-finite"),
    "inf_in_pose": (mutated("state", pose=array("<f8", [3], f8(math.inf, 0.0, 0.0))), "non-finite"),
    "nan_in_reference": (mutated("record", reference=array("<f8", [3], f8(0.0, 0.0, math.nan))), "non-finite"),
    "nan_in_endpoints": (mutated("telemetry", endpoints=array("<f8", [1, 2], f8(0.0, math.nan))), "non-finite"),
    "plan_v_outside": (mutated("best_last", plan=array("<f8", [18], np.r_[V_MAX + 1e-6, PLAN[1:]].tobytes())),
                       "outside"),
    "plan_omega_outside": (mutated("control", plan=array("<f8", [18], np.r_[PLAN[:-1], -4.0].tobytes())),
                           "outside"),
    "plan_nan_late": (mutated("best_last", plan=array("<f8", [18], np.r_[PLAN[:5], math.nan, PLAN[6:]].tobytes())),
                      "outside"),
    "plan_nan_first": (mutated("best_last", plan=array("<f8", [18], np.r_[math.nan, PLAN[1:]].tobytes())),
                       "outside"),
    "plan_inf": (mutated("control", plan=array("<f8", [18], np.r_[PLAN[:9], math.inf, PLAN[10:]].tobytes())),
                 "outside"),
    "control_v_outside": (mutated("control", v=V_MAX * 1.01), "v: 10.1 is not a finite float within +-10"),
    "control_omega_outside": (mutated("control", omega=-4.0), "omega:"),
    "control_omega_nan": (mutated("control", omega=math.nan), "omega"),
    "control_v_as_int": (mutated("control", v=1), "v:"),
    "state_negative_time": (mutated("state", t=-0.1), "t:"),
    "metrics_negative_error": (mutated("record", e_F=-1e-3), "e_F"),
    "metrics_fallback_2": (mutated("record", fallback=array("<i8", [3], np.array([0, 2, 0]).tobytes())),
                           "fallback: a value above 1"),
    "telemetry_neighbour_7": (mutated("telemetry", neighbours=array("<i8", [2], np.array([0, 7]).tobytes())),
                              "neighbours"),
    "telemetry_neighbour_self": (mutated("telemetry", neighbours=array("<i8", [2], np.array([0, 1]).tobytes())),
                                 "neighbours"),
    "telemetry_counts_not_per_link": (mutated("telemetry", overflow=array("<i8", [1], bytes(8))), "shape"),
    "telemetry_negative_count": (mutated("telemetry", dropped=array("<i8", [2], np.array([0, -1]).tobytes())),
                                 "below 0"),
    "telemetry_age_below_minus_1": (mutated("telemetry", age=array("<i8", [2], np.array([-2, 0]).tobytes())),
                                    "below -1"),
    "telemetry_more_generations_than_G": (mutated("telemetry_empty", best_cost=array("<f8", [101], bytes(808)),
                                                  spread=array("<f8", [101], bytes(808))), "best_cost: shape"),
    "telemetry_spread_length": (mutated("telemetry", spread=array("<f8", [2], bytes(16))), "shape"),
    "telemetry_too_many_endpoints": (mutated("telemetry_empty", endpoints=array("<f8", [101, 2], bytes(1616))),
                                     "endpoints: shape"),
    "telemetry_sent_negative": (mutated("telemetry", sent=-1), "sent"),
    "predictions_not_per_neighbour": (mutated("control", predictions=array("<f8", [3, 10, 2], bytes(480))), "shape"),
    "predictions_not_the_horizon": (mutated("control", predictions=array("<f8", [2, 9, 2], bytes(288))), "shape"),
    "predictions_inf": (mutated("control", predictions=array("<f8", [2, 10, 2], f8(math.inf, *[0.0] * 39))),
                        "non-finite"),
    "closed_loop_cost_negative": (mutated("record", closed_loop_cost=-0.1), "closed_loop_cost"),
    "closed_loop_cost_nan": (mutated("record", closed_loop_cost=math.nan), "closed_loop_cost"),
    "gap_negative": (mutated("record", nash_gap=-1e-9), "nash_gap"),
    "gap_inf": (mutated("record", optimality_gap=math.inf), "optimality_gap"),
    "grad_norm_negative": (mutated("telemetry", grad_norm=-1.0), "grad_norm"),
    "spread_inf": (mutated("telemetry", spread=array("<f8", [3], f8(0.0, math.inf, 0.0))), "non-finite"),
    "prediction_error_not_per_link": (mutated("record", prediction_error=array("<f8", [3], bytes(24))), "shape"),
    "prediction_error_negative": (mutated("record", prediction_error=array("<f8", [6], f8(0, 0, -1e-3, 0, 0, 0))),
                                  "negative"),
    "oversize": (mutated("best_last", pose=array("<f8", [3], bytes(MAX_MESSAGE_BYTES))), "exceeds"),
    "ext_type": (mutated("best_last", cost=msgpack.ExtType(5, b"x")), "max_ext_len"),
    "empty_ext_type": (mutated("best_last", cost=msgpack.ExtType(5, b"")), "msgpack ext type 5 not allowed"),
    "ext_timestamp": (mutated("best_last", cost=msgpack.Timestamp(1, 0)), "undecodable"),
    "non_str_key": (pack({**raw_of(messages()["best_last"]), 1: 2}), "undecodable"),
    "bytes_key": (pack({**raw_of(messages()["best_last"]), b"cost": 2}), "extra keys"),
    "deeply_nested_maps": (nested_maps(5000), "undecodable"),
    "nested_maps_in_a_field": (mutated("best_last", cost={"a": {"a": {"a": {}}}}), "cost"),
    "long_list": (pack(list(range(1000))), "undecodable"),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_input_raises_decode_error(decoder, name):
    data, reason = MALFORMED[name]
    with pytest.raises(DecodeError, match=re.escape(reason)):
        decoder.decode(data)


def test_generation_zero_alone_may_carry_a_nan_cost(decoder):
    assert math.isnan(decoder.decode(mutated("best_last", generation=0, cost=math.nan)).cost)
    with pytest.raises(DecodeError, match="cost"):
        decoder.decode(mutated("best_last", generation=1, cost=math.nan))


def test_bounds_allow_a_rounding_error_but_no_more(decoder):
    def over(eps):
        return mutated("best_last", plan=array("<f8", [18], np.r_[V_MAX + eps, PLAN[1:]].tobytes()))

    assert decoder.decode(over(1e-12)).plan[0] == V_MAX + 1e-12
    with pytest.raises(DecodeError):
        decoder.decode(over(1e-8))


def test_decode_accepts_bytearray_and_memoryview(decoder):
    assert_identical(decoder.decode(bytearray(GOOD)), decoder.decode(memoryview(GOOD)))


def test_try_decode_counts_the_rejection_and_returns_none(decoder):
    rejects = RejectLog(clock=lambda: 0.0)
    assert decoder.try_decode(b"\xc1", rejects, "best/2") is None
    assert decoder.try_decode(GOOD, rejects, "best/0").robot == 0
    assert rejects.count == 1 and rejects.latest.startswith("best/2: ")


# ---------------------------------------------------------------- reject log


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_reject_log_warns_at_most_once_per_interval(caplog):
    clock = Clock()
    log = RejectLog(logging.getLogger("test_codec.rejects"), interval_s=1.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="test_codec.rejects"):
        for k in range(5):  # within one interval: one line, for the first
            clock.now = 100.0 + 0.2 * k
            log.reject(f"reason {k}", "best/1")
        assert len(caplog.records) == 1 and log.count == 5 and log.pending == 4
        assert "rejected 1 message(s)" in caplog.records[0].getMessage()
        clock.now = 101.0  # the interval is over: the next reject reports everything since the last line
        log.reject("wrong run id", "best/2")
        assert len(caplog.records) == 2 and log.count == 6 and log.pending == 0
        line = caplog.records[1].getMessage()
        assert "rejected 5 message(s)" in line and "(6 in all)" in line and "best/2: wrong run id" in line
        assert "by key: best/1 4, best/2 1;" in line and log.by_key == {"best/1": 5, "best/2": 1}
        clock.now = 101.5
        log.reject("late one")
        assert len(caplog.records) == 2
        log.flush()
        log.flush()  # nothing pending: silent
        assert len(caplog.records) == 3 and "rejected 1 message(s)" in caplog.records[2].getMessage()
        assert "latest: late one" in caplog.records[2].getMessage()
        assert log.count == 7


# ---------------------------------------------------------------- fuzz


ODD_VALUES = [None, True, False, 0, -1, 1, 3, 2**63, -(2**63), 2**64 - 1, 0.0, -0.0, 1.5, math.nan, math.inf,
              -math.inf, 1e308, "", "plant", "best", "run-7f3a", "<f8", "<i8", "|O", b"", b"\x00" * 8, [], [3], ["<f8", [3]],
              ["<f8", [3], bytes(24)], ["<f8", [1, 2], bytes(16)], ["<i8", [2], bytes(16)], {}, {"schema": 2},
              msgpack.ExtType(1, b"")]


def mutate_bytes(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    op = rng.integers(5)
    if op == 0:  # flip bits
        for i in rng.integers(len(b), size=rng.integers(1, 4)):
            b[i] ^= 1 << int(rng.integers(8))
    elif op == 1:  # overwrite with random bytes
        i = int(rng.integers(len(b)))
        b[i:i + 4] = rng.bytes(4)
    elif op == 2:  # truncate
        del b[int(rng.integers(len(b))):]
    elif op == 3:  # insert
        i = int(rng.integers(len(b) + 1))
        b[i:i] = rng.bytes(int(rng.integers(1, 9)))
    else:  # delete a slice
        i = int(rng.integers(len(b)))
        del b[i:i + int(rng.integers(1, 9))]
    return bytes(b)


def mutate_structure(rng: np.random.Generator, d: dict) -> bytes:
    d = dict(d)
    key = list(d)[int(rng.integers(len(d)))]
    op = rng.integers(4)
    if op == 0:
        d[key] = ODD_VALUES[int(rng.integers(len(ODD_VALUES)))]
    elif op == 1:
        del d[key]
    elif op == 2 and isinstance(d[key], list) and len(d[key]) == 3:  # an array: tamper with one part
        dt, shape, buf = d[key]
        part = rng.integers(3)
        if part == 0:
            dt = ["<f4", "<i8", "<f8", "|b1", "<c16", "V8"][int(rng.integers(6))]
        elif part == 1:
            shape = [int(s) + int(rng.integers(-1, 2)) for s in shape] or [1]
        else:
            arr = np.frombuffer(buf, np.uint8).copy()
            if len(arr):
                arr[int(rng.integers(len(arr)))] = rng.integers(256)
            buf = arr.tobytes()[: len(arr) - int(rng.integers(2))]
        d[key] = [dt, shape, buf]
    else:
        d["extra" if rng.integers(2) else key] = d[key]
    return msgpack.packb(d)


def test_fuzzed_messages_decode_or_raise_decode_error(decoder):
    rng = np.random.default_rng(2024)
    valid = [encode(m) for m in messages().values()]
    raws = [msgpack.unpackb(v) for v in valid]
    outcomes = {"decoded": 0, "rejected": 0}
    for n in range(4000):
        k = int(rng.integers(len(valid)))
        data = mutate_bytes(rng, valid[k]) if n % 2 else mutate_structure(rng, raws[k])
        try:
            msg = decoder.decode(data)
        except DecodeError:
            outcomes["rejected"] += 1
            continue
        outcomes["decoded"] += 1
        assert type(msg) in KINDS.values()
        assert_identical(decoder.decode(encode(msg)), msg)  # what decodes is valid through and through
    assert outcomes["decoded"] > 100 and outcomes["rejected"] > 1000
