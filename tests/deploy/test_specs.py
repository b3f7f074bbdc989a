"""Input validation: the eager (torch) and deploy (numpy) checks agree on every bad input."""
import numpy as np
import pytest
import torch

from admap.config.presets import get_config
from admap.deploy.sample_inputs import sample_inputs
from admap.deploy.specs import InputError, validate_arrays, validate_inputs

KEYS = ("img", "camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego", "points")


def _set(key, index, value):
    return lambda d: d[key].__setitem__(index, value)


CASES = {
    "nan_image": ("img", _set("img", (0, 1, 2, 3, 4), np.nan)),
    "inf_aug": ("img_aug_matrix", _set("img_aug_matrix", (0, 0, 0, 0), np.inf)),
    "cameras": ("img", lambda d: d.update(img=d["img"][:, :-1])),
    "image_size": ("img", lambda d: d.update(img=d["img"][..., :-32])),
    "img_float64": ("img", lambda d: d.update(img=d["img"].astype(np.float64))),
    "not_rigid": ("camera2ego", _set("camera2ego", (0, 1, 0, 0), 3.0)),
    "scaled_rotation": ("camera2ego", lambda d: d["camera2ego"].__setitem__(
        (0, 2, slice(None, 3), slice(None, 3)), 2 * np.eye(3, dtype=np.float32))),
    "bottom_row": ("lidar2ego", _set("lidar2ego", (0, 3, 0), 0.5)),
    "singular_k": ("camera_intrinsics", lambda d: d.update(
        camera_intrinsics=np.zeros((1, d["img"].shape[1], 4, 4), np.float32))),
    "singular_k_3x3": ("camera_intrinsics", lambda d: d.update(
        camera_intrinsics=np.zeros((1, d["img"].shape[1], 3, 3), np.float32))),
    "k_shape": ("camera_intrinsics", lambda d: d.update(camera_intrinsics=d["camera_intrinsics"][..., :2])),
    "singular_aug": ("img_aug_matrix", _set("img_aug_matrix", (0, 0, 1, 1), 0.0)),
    "lidar2ego_shape": ("lidar2ego", lambda d: d.update(lidar2ego=d["lidar2ego"][0])),
    "point_channels": ("points", lambda d: d.update(points=d["points"][:, :3])),
    "points_1d": ("points", lambda d: d.update(points=d["points"][:, 0])),
    "points_nan": ("points", _set("points", (5, 1), np.nan)),
    "points_float64": ("points", lambda d: d.update(points=d["points"].astype(np.float64))),
    "no_points": ("points", lambda d: d.update(points=None)),
}


def _numpy_inputs(name="tiny_fusion"):
    cfg = get_config(name)
    return cfg, {k: v.numpy().copy() for k, v in sample_inputs(cfg, num_points=500, seed=1).items()}


def _error(fn) -> InputError:
    with pytest.raises(InputError) as ei:
        fn()
    return ei.value


def _both(cfg, d) -> tuple[InputError, InputError]:
    t = {k: None if d.get(k) is None else torch.from_numpy(np.ascontiguousarray(d[k])) for k in KEYS}
    return (_error(lambda: validate_inputs(cfg, *(t[k] for k in KEYS))),
            _error(lambda: validate_arrays(cfg, {k: v for k, v in d.items() if v is not None})))


def test_good_inputs_pass():
    for name in ("tiny_fusion", "tiny_camera"):
        cfg, d = _numpy_inputs(name)
        validate_arrays(cfg, d)
        validate_inputs(cfg, *(torch.from_numpy(d[k]) if k in d else None for k in KEYS))
        d["camera_intrinsics"] = np.ascontiguousarray(d["camera_intrinsics"][..., :3, :3])
        validate_arrays(cfg, d)


@pytest.mark.parametrize("case", list(CASES))
def test_torch_and_numpy_checks_agree(case):
    field, mutate = CASES[case]
    cfg, d = _numpy_inputs()
    mutate(d)
    eager, deploy = _both(cfg, d)
    assert eager.field == deploy.field == field
    assert str(eager) == str(deploy)


def test_camera_model_takes_no_points():
    cfg, d = _numpy_inputs("tiny_camera")
    d["points"] = np.zeros((3, 5), np.float32)
    eager, deploy = _both(cfg, d)
    assert eager.field == deploy.field == "points" and "no points" in str(deploy) and str(eager) == str(deploy)


def test_type_messages_name_the_array_kind():
    cfg, d = _numpy_inputs()
    t = [torch.from_numpy(d[k]) for k in KEYS]
    t[1] = d["camera2ego"]
    err = _error(lambda: validate_inputs(cfg, *t))
    assert err.field == "camera2ego" and "expected a torch.Tensor, got ndarray" in str(err)
    err = _error(lambda: validate_arrays(cfg, {**d, "points": torch.from_numpy(d["points"])}))
    assert err.field == "points" and "expected a numpy array, got Tensor" in str(err)
    err = _error(lambda: validate_inputs(cfg, *[x.double() if i == 0 else x for i, x in enumerate(t)]))
    assert str(err) == "img: expected dtype float32, got float64"
    err = _error(lambda: validate_arrays(cfg, {**d, "img": d["img"].astype(np.float64)}))
    assert str(err) == "img: expected dtype float32, got float64"
