"""Input validation: the eager (torch) and deploy (numpy) checks agree on every bad input."""
import numpy as np
import pytest
import torch

from admap.config.resolve import resolve_config
from admap.deploy.sample_inputs import sample_inputs
from admap.modeling.inputs import validate_inputs
from admap.structures.specs import MAX_ABS, InputError, validate_arrays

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
    # finite but large enough that the model's float32 arithmetic overflows (outputs NaN / inf)
    "points_intensity_3e38": ("points", lambda d: d["points"].__setitem__((slice(None), 3), 3e38)),
    "points_x_beyond_bound": ("points", _set("points", (0, 0), -2e5)),
    "points_time_beyond_bound": ("points", _set("points", (9, 4), 1e6)),
    "img_beyond_bound": ("img", _set("img", (0, 1, 0, 0, 0), 1e5)),
    "camera2ego_translation": ("camera2ego", _set("camera2ego", (0, 3, 1, 3), -1e6)),
    "lidar2ego_translation": ("lidar2ego", _set("lidar2ego", (0, 2, 3), 1e30)),
    "intrinsics_beyond_bound": ("camera_intrinsics", _set("camera_intrinsics", (0, 2, 0, 0), 1e7)),
    "aug_beyond_bound": ("img_aug_matrix", _set("img_aug_matrix", (0, 4, 0, 3), 1e5)),
}


def _numpy_inputs(name="tiny_fusion"):
    cfg = resolve_config(name)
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
    assert eager.field == deploy.field == "points"
    assert "no points" in str(deploy)
    assert str(eager) == str(deploy)


def test_type_messages_name_the_array_kind():
    cfg, d = _numpy_inputs()
    t = [torch.from_numpy(d[k]) for k in KEYS]
    t[1] = d["camera2ego"]
    err = _error(lambda: validate_inputs(cfg, *t))
    assert err.field == "camera2ego"
    assert "expected a torch.Tensor, got ndarray" in str(err)
    err = _error(lambda: validate_arrays(cfg, {**d, "points": torch.from_numpy(d["points"])}))
    assert err.field == "points"
    assert "expected a numpy array, got Tensor" in str(err)
    err = _error(lambda: validate_inputs(cfg, *[x.double() if i == 0 else x for i, x in enumerate(t)]))
    assert str(err) == "img: expected dtype float32, got float64"
    err = _error(lambda: validate_arrays(cfg, {**d, "img": d["img"].astype(np.float64)}))
    assert str(err) == "img: expected dtype float32, got float64"


@pytest.mark.parametrize(("case", "words"), [
    ("points_intensity_3e38", "points: point values (metres, intensity, seconds) must lie within +-100000, "
                              "got 3e+38 in column 3 (intensity)"),
    ("camera2ego_translation", "camera2ego: translations (metres) must lie within +-100000, got 1e+06 for camera 3"),
    ("intrinsics_beyond_bound", "camera_intrinsics: intrinsics entries (pixels) must lie within +-1e+06, "
                                "got 1e+07 for camera 2"),
])
def test_bound_messages_name_the_column_or_camera(case, words):
    _field, mutate = CASES[case]
    cfg, d = _numpy_inputs()
    mutate(d)
    eager, deploy = _both(cfg, d)
    assert str(deploy).startswith(words)
    assert str(eager) == str(deploy)
    if "camera" in words:
        assert cfg.camera_names[int(words[-1])] in str(deploy)


def test_values_at_the_bounds_pass():
    """Each bound is inclusive: the largest accepted value of every input passes both checks."""
    cfg, d = _numpy_inputs()
    d["points"][:, 3:] = MAX_ABS["points"]
    d["points"][0, 0] = -MAX_ABS["points"]
    d["img"][0, 0, 0, 0, 0] = MAX_ABS["img"]
    d["camera2ego"][0, 1, :3, 3] = MAX_ABS["translation"]
    d["lidar2ego"][0, :3, 3] = -MAX_ABS["translation"]
    d["camera_intrinsics"][0, 0, 0, 0] = MAX_ABS["camera_intrinsics"]
    d["img_aug_matrix"][0, 0, 0, 3] = MAX_ABS["img_aug_matrix"]
    validate_arrays(cfg, d)
    validate_inputs(cfg, *(torch.from_numpy(d[k]) for k in KEYS))
