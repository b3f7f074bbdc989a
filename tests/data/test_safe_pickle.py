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
    assert info["sensor2lidar_rotation"].dtype == np.float32 and info["sensor2lidar_rotation"][2, 1] == 7
    assert info["names"].tolist() == ["car", "bus"] and info["objs"][1] == "x"
    assert info["scalar"] == 2.5 and info["count"] == 7 and info["set"] == {1, 2} and info["raw"] == b"\x00\xff"
    assert out["metadata"]["version"] == "v1.0-trainval"


@pytest.mark.parametrize("protocol", [2, 5])
def test_refuses_os_system_and_names_it(tmp_path, protocol):
    marker = tmp_path / "ran"
    payload = pickle.dumps(_System(f"touch {marker}"), protocol=protocol)
    with pytest.raises(safe_pickle.UnsafePickleError) as err:
        safe_pickle.loads(payload, "infos.pkl")
    assert err.value.name in ("posix.system", "os.system")
    assert err.value.name in str(err.value) and "infos.pkl" in str(err.value)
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
    with pytest.raises(FrameError, match="missing.pkl"):
        safe_pickle.load(tmp_path / "missing.pkl")
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle at all")
    with pytest.raises(FrameError, match="bad.pkl: not a readable pickle"):
        safe_pickle.load(bad)
