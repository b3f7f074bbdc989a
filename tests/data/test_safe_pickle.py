import os
import pickle
import subprocess

import numpy as np
import pytest

from admap.data import safe_pickle
from admap.data.frame import FrameError


class _System:
    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


class _Eval:
    def __reduce__(self):
        return eval, ("1 + 1",)


class _Plain:
    pass


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_admits_the_converters_contents(protocol):
    obj = {"infos": [{"token": "abc", "timestamp": 1533151603547590, "cam_intrinsic": np.eye(3) * 2,
                      "sensor2lidar_rotation": np.arange(9, dtype=np.float32).reshape(3, 3),
                      "names": np.array(["car", "bus"]), "objs": np.array([1, "x"], dtype=object),
                      "scalar": np.float64(2.5), "count": np.int64(7), "flags": np.array([True, False]),
                      "pair": (1, 2.0), "set": {1, 2}, "raw": b"\x00\xff", "none": None}],
           "metadata": {"version": "v1.0-trainval"}}
    out = safe_pickle.loads(pickle.dumps(obj, protocol=protocol))
    info = out["infos"][0]
    assert np.array_equal(info["cam_intrinsic"], np.eye(3) * 2)
    assert info["sensor2lidar_rotation"].dtype == np.float32
    assert info["sensor2lidar_rotation"][2, 1] == 7
    assert info["names"].tolist() == ["car", "bus"]
    assert info["objs"][1] == "x"
    assert info["scalar"] == 2.5
    assert info["count"] == 7
    assert info["set"] == {1, 2}
    assert info["raw"] == b"\x00\xff"
    assert out["metadata"]["version"] == "v1.0-trainval"


@pytest.mark.parametrize("protocol", [2, 5])
def test_refuses_os_system_and_names_it(tmp_path, protocol):
    marker = tmp_path / "ran"
    payload = pickle.dumps(_System(f"touch {marker}"), protocol=protocol)
    with pytest.raises(safe_pickle.UnsafePickleError) as err:
        safe_pickle.loads(payload, "infos.pkl")
    assert err.value.name in ("posix.system", "os.system")
    assert err.value.name in str(err.value)
    assert "infos.pkl" in str(err.value)
    assert not marker.exists()


def test_refuses_builtins_outside_the_list_and_plain_objects():
    with pytest.raises(safe_pickle.UnsafePickleError, match=r"builtins\.eval"):
        safe_pickle.loads(pickle.dumps(_Eval()))
    with pytest.raises(safe_pickle.UnsafePickleError, match=r"copyreg\._reconstructor|test_safe_pickle\._Plain"):
        safe_pickle.loads(pickle.dumps(_Plain(), protocol=0))
    with pytest.raises(safe_pickle.UnsafePickleError, match=r"subprocess\.Popen"):
        safe_pickle.loads(pickle.dumps(subprocess.Popen, protocol=4))


def test_loads_old_numpy_module_paths():
    """Pickles from numpy 1.x name ``numpy.core.multiarray._reconstruct``."""
    data = pickle.dumps(np.arange(4.0), protocol=2)
    assert b"numpy._core.multiarray" in data or b"numpy.core.multiarray" in data
    old = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert np.array_equal(safe_pickle.loads(old), np.arange(4.0))


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(FrameError, match=r"missing\.pkl"):
        safe_pickle.load(tmp_path / "missing.pkl")
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle at all")
    with pytest.raises(FrameError, match=r"bad\.pkl: not a readable pickle"):
        safe_pickle.load(bad)


# ----------------------------------------------------------------------------- bounds

class _Reduce:
    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def test_a_3gb_info_file_is_refused_before_it_is_read(tmp_path):
    """A real 3 GB file on disk (sparse): one protocol-5 BYTEARRAY8 of 3e9 bytes."""
    import struct

    n = 3_000_000_000
    path = tmp_path / "huge.pkl"
    with open(path, "wb") as f:
        f.write(b"\x80\x05\x96" + struct.pack("<Q", n))
        f.seek(11 + n)
        f.write(b".")
    assert path.stat().st_size == n + 12
    before = _peak_rss_mb()
    with pytest.raises(safe_pickle.PickleLimitError) as err:
        safe_pickle.load(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert "huge.pkl" in msg
    assert "3.0 GB" in msg
    assert "limit" in msg
    assert _peak_rss_mb() - before < 100


@pytest.mark.parametrize(("payload", "what"), [
    (_Reduce(bytearray, 3_000_000_000), r"builtins\.bytearray\(3000000000\) would allocate 3\.0 GB"),
    (_Reduce(bytes, 10**10), r"builtins\.bytes\(10000000000\) would allocate 10\.0 GB"),
    (_Reduce(list, range(10**12)), r"builtins\.list\(<range of 1000000000000>\)"),
    (_Reduce(frozenset, range(10**9)), r"builtins\.frozenset\(<range of 1000000000>\)"),
    (_Reduce(np._core.multiarray._reconstruct, np.ndarray, (50_000, 50_000), "f8"),
     r"numpy array of shape \(50000, 50000\) x 8 bytes would allocate 20\.0 GB"),
])
def test_constructors_are_charged_before_they_allocate(payload, what):
    data = pickle.dumps({"infos": [payload]}, protocol=2)
    assert len(data) < 200
    before = _peak_rss_mb()
    with pytest.raises(safe_pickle.PickleLimitError, match=what) as err:
        safe_pickle.loads(data, "tiny.pkl")
    assert str(err.value).startswith("tiny.pkl: refused: ")
    assert "\n" not in str(err.value)
    assert _peak_rss_mb() - before < 100


def test_one_string_encoded_many_times_exhausts_the_budget():
    """Memo references make a small file name a big object many times; each copy is charged."""
    import codecs

    s = "x" * 1_000_000
    data = pickle.dumps([_Reduce(codecs.encode, s, "latin1") for _ in range(100)], protocol=2)
    assert len(data) < 1_100_000
    with pytest.raises(safe_pickle.PickleLimitError, match=r"_codecs\.encode would allocate 1\.0 MB"):
        safe_pickle.loads(data)
    assert len(safe_pickle.loads(pickle.dumps([_Reduce(codecs.encode, s, "latin1")] * 3, protocol=2))) == 3


def test_a_huge_memo_index_is_refused_before_the_unpickler_grows_its_memo():
    """LONG_BINPUT 0xfffffff0: the C unpickler would grow its memo array to that index (64 GB)."""
    import struct

    data = b"\x80\x02K\x07r" + struct.pack("<I", 0xFFFFFFF0) + b"."
    before = _peak_rss_mb()
    with pytest.raises(safe_pickle.PickleLimitError, match=r"refused: memo index 4294967280 at byte 4; a pickle "
                                                           r"numbers its memo entries in order \(next: 0\)"):
        safe_pickle.loads(data)
    with pytest.raises(safe_pickle.PickleLimitError, match=r"memo index 99999999999 at byte 4"):
        safe_pickle.loads(b"\x80\x02K\x07p99999999999\n.")
    assert _peak_rss_mb() - before < 100
    shared = [1, 2]
    back = safe_pickle.loads(pickle.dumps([shared, shared, {"a": shared}], protocol=2))
    assert back == [[1, 2]] * 2 + [{"a": [1, 2]}]
    assert back[0] is back[1]


@pytest.mark.parametrize(("opcode", "name"),
                         [(b"\x96", "BYTEARRAY8"), (b"\x8e", "BINBYTES8"), (b"\x8d", "BINUNICODE8")])
def test_a_declared_length_beyond_the_data_is_refused(opcode, name):
    """BYTEARRAY8 / BINBYTES8 / BINUNICODE8 of 3 GB in a 20-byte file: the C unpickler would
    allocate the declared length before it reads."""
    import struct

    data = b"\x80\x05" + opcode + struct.pack("<Q", 3_000_000_000) + b"abc."
    with pytest.raises(safe_pickle.PickleLimitError, match=rf"refused: {name} at byte 2 declares 3\.0 GB, "
                                                           r"4 bytes of data follow"):
        safe_pickle.loads(data)
    with pytest.raises(safe_pickle.PickleLimitError, match=r"a frame at byte 2 declares 1\.0 GB"):
        safe_pickle.loads(b"\x80\x04\x95" + struct.pack("<Q", 10**9) + b"K\x01.")
    with pytest.raises(FrameError, match=r"not a readable pickle \(it ends before its STOP opcode\)"):
        safe_pickle.loads(pickle.dumps({"a": 1}, protocol=2)[:-1])


def test_byte_swapped_array_copies_are_charged():
    """numpy copies the data of a byte-swapped array state: many arrays over one memoized
    string would build far more than the file holds."""
    raw = np.arange(125_000, dtype=">f8")
    arrays = [raw.copy() for _ in range(3)]
    back = safe_pickle.loads(pickle.dumps(arrays, protocol=2))
    assert all(type(a) is np.ndarray for a in back)
    assert np.array_equal(back[2], raw)
    state = raw.__reduce__()[2]      # (1, shape, dtype, is_fortran, 1 MB of bytes): one object, memoized

    class _Many:
        def __reduce__(self):
            return list, ([_Build(state) for _ in range(40)],)

    class _Build:
        def __init__(self, st):
            self.st = st

        def __reduce__(self):
            return np._core.multiarray._reconstruct, (np.ndarray, (0,), b"b"), self.st

    data = pickle.dumps(_Many(), protocol=2)
    assert len(data) < 1_300_000
    with pytest.raises(safe_pickle.PickleLimitError, match=r"numpy array state would allocate 1\.0 MB"):
        safe_pickle.loads(data)


def test_arrays_come_back_as_plain_ndarrays():
    obj = {"a": np.eye(3), "t": (np.zeros(2), [np.ones(1)]), "o": np.array([np.arange(2), None], dtype=object)}
    for protocol in (2, 4, 5):
        back = safe_pickle.loads(pickle.dumps(obj, protocol=protocol))
        assert type(back["a"]) is np.ndarray
        assert type(back["t"][0]) is np.ndarray
        assert type(back["t"][1][0]) is np.ndarray
        assert type(back["o"][0]) is np.ndarray
        assert np.array_equal(back["a"], np.eye(3))


def test_deep_nesting_is_refused_in_one_line():
    """200000 nested lists with an array at the bottom (the arrays are made plain by a walk)."""
    inner = pickle.dumps(np.zeros(2), protocol=2)[2:-1]
    data = b"\x80\x02" + b"]" * 200_000 + inner + b"a" * 200_000 + b"."
    with pytest.raises(safe_pickle.PickleLimitError, match="refused: the pickle nests its containers too deeply"):
        safe_pickle.loads(data)


def test_the_size_limit_is_a_setting(tmp_path, monkeypatch):
    path = tmp_path / "infos.pkl"
    path.write_bytes(pickle.dumps({"infos": list(range(1000))}, protocol=2))
    with pytest.raises(safe_pickle.PickleLimitError,
                       match=r"infos\.pkl: refused: the info file is 2\.8 KB, over the 1\.0 KB limit"):
        safe_pickle.load(path, max_bytes=1000)
    monkeypatch.setenv(safe_pickle.MAX_BYTES_ENV, "1000")
    with pytest.raises(safe_pickle.PickleLimitError, match=r"over the 1\.0 KB limit"):
        safe_pickle.load(path)
    monkeypatch.setenv(safe_pickle.MAX_BYTES_ENV, "1e9")
    with pytest.raises(FrameError, match=r"ADMAP_MAX_INFO_BYTES: expected a positive number of bytes, got '1e9'"):
        safe_pickle.load(path)
    monkeypatch.delenv(safe_pickle.MAX_BYTES_ENV)
    assert safe_pickle.load(path)["infos"][-1] == 999
