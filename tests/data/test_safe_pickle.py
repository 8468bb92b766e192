"""Tests for the restricted unpickler (vtp_jax.data.safe_pickle)."""

import collections
import os
import pickle
import subprocess

import numpy as np
import pytest

from vtp_jax.data.safe_pickle import PickleReadError, UnsafePickleError, load_pickle


FIXTURES = [
    "voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl",
    "voxelpose_fixtures/campus/pred_campus_maskrcnn_hrnet_coco.pkl",
    "voxelpose_fixtures/shelf/panoptic_training_pose.pkl",
    "voxelpose_fixtures/campus/panoptic_training_pose.pkl",
]


@pytest.mark.parametrize("relative", FIXTURES)
def test_real_fixtures_load_like_pickle(data_file, relative):
    path = data_file(relative)
    ours = load_pickle(path)
    with open(path, "rb") as f:
        reference = pickle.load(f)  # trusted read-only fixture: the reference result
    assert type(ours) is type(reference)
    assert len(ours) == len(reference) > 0
    items = ours.items() if isinstance(ours, dict) else enumerate(ours)
    for key, value in items:
        expected = reference[key]
        if isinstance(value, dict):
            assert value.keys() == expected.keys()
            for name in value:
                np.testing.assert_array_equal(value[name], expected[name])
        else:
            assert len(value) == len(expected)
            for a, b in zip(value, expected):
                np.testing.assert_array_equal(a["pred"], b["pred"])


def test_real_detections_fixture_structure(data_file):
    data = load_pickle(data_file(FIXTURES[0]))
    assert isinstance(data, collections.defaultdict)
    pred = data["0_0"][0]["pred"]
    assert pred.shape == (17, 3) and pred.dtype == np.float64


PAYLOADS = {
    # numpy 2 writes numpy._core, numpy 1.x numpy.core: both must load.
    "arrays": [np.arange(6.0).reshape(2, 3), np.array([1, 2], np.int32), np.array(["a", "b"]),
               np.zeros(2, dtype=[("a", "<f4"), ("b", "i2")]), np.array([1.0], ">f8"),
               np.array([{"x": 1}], dtype=object)],
    "scalars": [np.float64(1.5), np.int64(3), np.bool_(True)],
    "containers": collections.defaultdict(list, a=[1, (2, 3)], b={4, 5}, c=frozenset([6]),
                                          d=collections.OrderedDict(e=complex(1, 2)),
                                          f=bytearray(b"xy"), g=b"raw", h=None),
}


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
@pytest.mark.parametrize("name", sorted(PAYLOADS))
def test_roundtrip_allowed_types(tmp_path, protocol, name):
    path = tmp_path / "ok.pkl"
    raw = pickle.dumps(PAYLOADS[name], protocol=protocol)
    path.write_bytes(raw)
    loaded = load_pickle(path)
    # The reference is plain pickle on our own bytes (numpy itself drops the byte
    # order of '>f8' at protocol 2, so compare with what pickle gives, not the input).
    reference = pickle.loads(raw)
    if name == "containers":
        assert loaded == reference == PAYLOADS[name]
        assert loaded["missing"] == []  # default_factory list survived
    else:
        assert len(loaded) == len(reference) == len(PAYLOADS[name])
        for a, b in zip(loaded, reference):
            assert type(a) is type(b)
            np.testing.assert_array_equal(a, b)
            assert getattr(a, "dtype", None) == getattr(b, "dtype", None)


def test_numpy1_module_names_load(tmp_path):
    # Rewrite a numpy-2 pickle to the numpy 1.x module name, as the fixtures use.
    raw = pickle.dumps(np.arange(3.0), protocol=2)
    assert b"numpy._core.multiarray" in raw
    path = tmp_path / "np1.pkl"
    path.write_bytes(raw.replace(b"numpy._core.multiarray", b"numpy.core.multiarray"))
    np.testing.assert_array_equal(load_pickle(path), np.arange(3.0))


class _Evil:
    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


def _evil_cases(marker):
    cmd = f"touch {marker}"
    return {
        "os.system": pickle.dumps(_Evil(os.system, cmd), protocol=2),
        "builtins.eval": pickle.dumps(_Evil(eval, f"open({str(marker)!r}, 'w')"), protocol=4),
        "subprocess.Popen": pickle.dumps(_Evil(subprocess.Popen, ["touch", str(marker)])),
        # Hand-written protocol-0 opcodes: GLOBAL 'os system', MARK, STRING, TUPLE, REDUCE.
        "hand-written os.system": f"cos\nsystem\n(S'{cmd}'\ntR.".encode(),
        # A gadget inside an allowed-looking module.
        "numpy gadget": b"cnumpy.testing._private.utils\nrunstring\n(S'1'\n}tR.",
        # Hidden in a container, after innocent data.
        "nested": pickle.dumps({"pred": [np.zeros(3), _Evil(os.system, cmd)]}),
    }


@pytest.mark.parametrize("case", sorted(_evil_cases("x")))
def test_refuses_code_execution(tmp_path, case):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(_evil_cases(marker)[case])
    with pytest.raises(UnsafePickleError) as info:
        load_pickle(path)
    message = str(info.value)
    assert str(path) in message
    assert "refused" in message
    assert not marker.exists()


@pytest.mark.parametrize("case,global_name", [("os.system", "system"),
                                               ("builtins.eval", "eval"),
                                               ("subprocess.Popen", "Popen")])
def test_refusal_names_the_global(tmp_path, case, global_name):
    path = tmp_path / "evil.pkl"
    path.write_bytes(_evil_cases(tmp_path / "m")[case])
    with pytest.raises(UnsafePickleError, match=rf"refused to load global '\w+\.{global_name}'"):
        load_pickle(path)


@pytest.mark.parametrize("cut", [1, 10, 0.5, -1])
def test_truncated_pickle_is_a_clear_error(tmp_path, data_file, cut):
    raw = data_file(FIXTURES[0]).read_bytes()
    n = int(len(raw) * cut) if isinstance(cut, float) else (cut if cut > 0 else len(raw) + cut)
    path = tmp_path / "truncated.pkl"
    path.write_bytes(raw[:n])
    with pytest.raises(PickleReadError, match="truncated or corrupt") as info:
        load_pickle(path)
    assert str(path) in str(info.value)


def test_garbage_and_empty_files(tmp_path):
    for name, raw in [("empty.pkl", b""), ("text.pkl", b"not a pickle at all")]:
        path = tmp_path / name
        path.write_bytes(raw)
        with pytest.raises(PickleReadError, match=name):
            load_pickle(path)
    with pytest.raises(FileNotFoundError):
        load_pickle(tmp_path / "absent.pkl")
