"""The restricted unpickler: malicious pickles are refused before anything runs; real data loads."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from fte_pipeline.sources.base import SourceError
from fte_pipeline.sources.safe_pickle import CorruptPickleError, UnsafePickleError, load_pickle, loads_pickle

REPO = Path(__file__).resolve().parents[1]
SAMPLE_SCENE = REPO / "data/sample/nuscenes/scenarionet/sd_nuscenes_v1.0-mini_scene-0061.pkl"


class _SystemCall:
    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


class _EvalCall:
    def __reduce__(self):
        return (eval, ("1 + 1",))


def test_os_system_reduce_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"tracks": _SystemCall(f"touch {marker}")}))
    with pytest.raises(UnsafePickleError) as info:
        load_pickle(path)
    message = str(info.value)
    assert str(path) in message
    assert "system" in message and ("posix" in message or "os" in message)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_builtins_callables_are_refused(tmp_path, protocol):
    path = tmp_path / "eval.pkl"
    path.write_bytes(pickle.dumps([_EvalCall()], protocol=protocol))
    with pytest.raises(UnsafePickleError, match=r"(builtins|__builtin__)\.eval"):
        load_pickle(path)


def test_codecs_encode_only_for_latin1():
    # protocol-2 bytes are stored as _codecs.encode(text, "latin1"): admitted
    assert loads_pickle(pickle.dumps(b"\x00\xffabc", protocol=2)) == b"\x00\xffabc"
    crafted = b"\x80\x02c_codecs\nencode\nq\x00X\x03\x00\x00\x00abcq\x01X\x05\x00\x00\x00rot13q\x02\x86q\x03Rq\x04."
    with pytest.raises(CorruptPickleError, match="latin-1"):
        loads_pickle(crafted, "crafted.pkl")


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_and_builtins_round_trip(protocol):
    value = {
        "f": np.arange(12, dtype=np.float64).reshape(3, 4),
        "b": np.array([True, False]),
        "s": np.array(["a", "bc"]),
        "o": np.array([{"k": 1}, None], dtype=object),
        "scalar": np.float32(1.5),
        "int": np.int64(7),
        "dtype": np.dtype("<f4"),
        "set": {1, 2},
        "frozen": frozenset({"x"}),
        "tuple": (1, 2.5, "s", None, True),
        "bytes": b"\x00\x01",
        "complex": 1 + 2j,
    }
    out = loads_pickle(pickle.dumps(value, protocol=protocol))
    assert out.keys() == value.keys()
    for key in ("f", "b", "s"):
        np.testing.assert_array_equal(out[key], value[key])
        assert out[key].dtype == value[key].dtype
    assert out["o"][0] == {"k": 1} and out["o"][1] is None
    assert out["scalar"] == np.float32(1.5) and out["scalar"].dtype == np.float32
    assert out["int"] == 7 and out["dtype"] == np.dtype("<f4")
    for key in ("set", "frozen", "tuple", "bytes", "complex"):
        assert out[key] == value[key]


def test_truncated_and_garbage_pickles_name_the_file(tmp_path):
    data = pickle.dumps({"a": np.arange(100)}, protocol=4)
    truncated = tmp_path / "truncated.pkl"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptPickleError, match="truncated.pkl.*corrupt or truncated"):
        load_pickle(truncated)
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"this is not a pickle")
    with pytest.raises(CorruptPickleError, match="garbage.pkl"):
        load_pickle(garbage)
    with pytest.raises(SourceError, match="missing.pkl.*cannot read"):
        load_pickle(tmp_path / "missing.pkl")


@pytest.mark.skipif(not SAMPLE_SCENE.exists(), reason="bundled nuScenes sample missing")
def test_real_scenarionet_scene_loads():
    data = load_pickle(SAMPLE_SCENE)
    assert data["id"] == "scene-0061"
    ego = data["tracks"][data["metadata"]["sdc_id"]]["state"]
    assert ego["position"].shape == (data["length"], 3) and ego["position"].dtype == np.float64
    assert data["metadata"]["map"] == "singapore-onenorth"


def test_scenarionet_v12_defaultdict_counters_load_as_plain_dicts():
    from collections import OrderedDict, defaultdict

    counts = defaultdict(int, {"VEHICLE": 52, "PEDESTRIAN": 15})
    for protocol in (0, 2, 4, 5):
        loaded = loads_pickle(pickle.dumps({"num_moving_objects_each_type": counts, "o": OrderedDict(a=1)}, protocol=protocol))
        assert loaded == {"num_moving_objects_each_type": {"VEHICLE": 52, "PEDESTRIAN": 15}, "o": {"a": 1}}
        assert type(loaded["num_moving_objects_each_type"]) is dict  # nothing that can call a factory later
    assert loads_pickle(pickle.dumps(defaultdict(list))) == {}


def test_defaultdict_with_a_callable_factory_is_refused():
    import codecs
    from collections import defaultdict

    # _codecs.encode is an admitted global, but not as a default factory
    with pytest.raises(CorruptPickleError, match="default factory"):
        loads_pickle(pickle.dumps(defaultdict(codecs.encode)), "factory.pkl")
    with pytest.raises(UnsafePickleError, match=r"refused class posix\.system|refused class os\.system"):
        loads_pickle(pickle.dumps(defaultdict(os.system)), "factory.pkl")
