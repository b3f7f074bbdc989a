"""Read the research code's Python config files (ADMap and MapTRv2) without executing them.

The published configs are plain module-level assignments of literals, names, arithmetic
and ``dict(...)`` calls. :func:`parse_config_text` evaluates exactly that subset with
:mod:`ast` (any other construct becomes an opaque value that only fails when the model
dict actually depends on it); :func:`config_from_official` maps the ``model`` dict onto
:class:`~admap.config.presets.ADMapConfig` and rejects settings this package does not implement.

The text is untrusted, so what the evaluator computes is bounded: the file's size
(:data:`MAX_TEXT_BYTES`), every integer's bits (:data:`MAX_INT_BITS`), every value's size
(:data:`MAX_ITEMS`: characters of a string, entries of a container counted through its
nesting), the nesting of expressions (:data:`MAX_DEPTH`) and the work of the whole file
(:data:`MAX_WORK`: items built, copied or compared). Operations that would allocate
(``*``, ``+``, ``**``, ``sum``, ``round``) are checked *before* they run. Going over a limit
is a :class:`ConfigLimitError` naming the line, for the whole file (not an opaque value).
"""
from __future__ import annotations

import ast
import math
import operator
from pathlib import Path
from typing import Any

from admap.config.constants import AV2_PAD_RGB
from admap.config.errors import ConfigError
from admap.config.presets import AV2_CAMERAS, MAP_CLASSES, NUSCENES_CAMERAS, ADMapConfig, padded_size
from admap.config.translate import DECOUPLED_LAYER, head_kwargs, head_training_settings, lss_kwargs


class UnsupportedConfigError(ConfigError):
    """The official config asks for something admap does not implement (or cannot read)."""


MAX_TEXT_BYTES = 1 << 20
MAX_INT_BITS = 4096
MAX_ITEMS = 1 << 20
MAX_DEPTH = 100
MAX_WORK = 10_000_000
MAX_ROUND_DIGITS = 1000


class ConfigLimitError(UnsupportedConfigError):
    """The config text asks the reader to compute more than its limits allow (module docstring)."""


class _Opaque:
    """A value the safe evaluator could not compute; fails only when used."""

    def __init__(self, why: str):
        self.why = why

    def __repr__(self):
        return f"<unevaluated: {self.why}>"


_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv, ast.FloorDiv: operator.floordiv, ast.Mod: operator.mod,
           ast.Pow: operator.pow}
_UNOPS = {ast.USub: operator.neg, ast.UAdd: operator.pos, ast.Not: operator.not_}
_CMPOPS = {ast.Eq: operator.eq, ast.NotEq: operator.ne, ast.Lt: operator.lt, ast.LtE: operator.le,
           ast.Gt: operator.gt, ast.GtE: operator.ge}
_CALLS = {"dict": dict, "list": list, "tuple": tuple, "len": len, "int": int, "float": float,
          "min": min, "max": max, "sum": sum, "abs": abs, "round": round}


_SEQUENCES = (str, bytes, list, tuple)


def _short(node: ast.AST, limit: int = 60) -> str:
    text = ast.unparse(node)
    return text if len(text) <= limit else text[:limit - 3] + "..."


class _Evaluator:
    """Evaluates the allowed expressions, within the limits of the module docstring."""

    def __init__(self, env: dict[str, Any]):
        self.env = env
        self.depth = 0
        self.work = 0
        self.line: int | str = "?"
        self._sizes: dict[int, int] = {}
        self._keep: list = []      # the measured containers, so that their ids stay theirs

    def __call__(self, node: ast.AST) -> Any:
        method = getattr(self, f"_{type(node).__name__}", None)
        line = getattr(node, "lineno", None)
        if line is not None:
            self.line = line
        if method is None:
            raise UnsupportedConfigError(f"line {self.line}: {type(node).__name__} is not allowed in a config")
        self.depth += 1
        try:
            if self.depth > MAX_DEPTH:
                raise self.limit(f"expressions nested deeper than {MAX_DEPTH} levels")
            value = method(node)
        finally:
            self.depth -= 1
        if isinstance(value, _Opaque):
            raise UnsupportedConfigError(f"line {self.line}: uses {value!r}")
        self.charge(1)
        self.size(value)
        return value

    # ------------------------------------------------------------------ limits

    def limit(self, what: str) -> ConfigLimitError:
        return ConfigLimitError(f"config line {self.line}: {what}")

    def charge(self, n: int) -> None:
        self.work += n
        if self.work > MAX_WORK:
            raise self.limit(f"the file asks for more than {MAX_WORK} items of work (built, copied or compared); "
                             "a config is evaluated within that")

    def check_items(self, n: int, what: str) -> None:
        if n > MAX_ITEMS:
            raise self.limit(f"{what} makes a value of {n} items; a config value may hold at most {MAX_ITEMS} "
                             "(characters of a string, entries of a container counted through its nesting)")

    def size(self, v) -> int:
        """``v``'s size in items (module docstring); checks it and the bits of an integer."""
        if isinstance(v, int):
            if v.bit_length() > MAX_INT_BITS:
                raise self.limit(f"an integer of {v.bit_length()} bits; a config integer may have at most "
                                 f"{MAX_INT_BITS}")
            return 1
        if isinstance(v, (str, bytes)):
            n = max(len(v), 1)
            self.check_items(n, "a string")
            return n
        if not isinstance(v, (list, tuple, dict, set, frozenset)):
            return 1
        known = self._sizes.get(id(v))
        if known is not None:
            return known
        self.charge(len(v))
        parts = [*v.keys(), *v.values()] if isinstance(v, dict) else v
        n = 1 + sum(self.size(p) for p in parts)
        self.check_items(n, f"a {type(v).__name__}")
        self._sizes[id(v)] = n
        self._keep.append(v)
        return n

    def check_binop(self, op: ast.operator, a, b, what: str) -> None:
        """Refuse, before computing it, a ``*``, ``+`` or ``**`` whose result is over the limits."""
        is_int = lambda x: isinstance(x, int)
        if isinstance(op, ast.Mult):
            if (isinstance(a, _SEQUENCES) and is_int(b)) or (isinstance(b, _SEQUENCES) and is_int(a)):
                seq, times = (a, b) if is_int(b) else (b, a)
                times = max(int(times), 0)
                self.check_items(times * max(self.size(seq) - (not isinstance(seq, (str, bytes))), 0) + 1, what)
                self.charge(times * len(seq))
            elif is_int(a) and is_int(b) and a.bit_length() + b.bit_length() > MAX_INT_BITS + 1:
                raise self.limit(f"{what} has about {a.bit_length() + b.bit_length()} bits; a config integer may "
                                 f"have at most {MAX_INT_BITS}")
        elif isinstance(op, ast.Add) and isinstance(a, _SEQUENCES) and type(a) is type(b):
            self.check_items(self.size(a) + self.size(b), what)
            self.charge(len(a) + len(b))
        elif isinstance(op, ast.Pow) and is_int(a) and is_int(b) and b > 0 and abs(a) > 1:
            bits = b * math.log2(abs(a))
            if bits > MAX_INT_BITS:
                raise self.limit(f"{what} would have about {bits:.0f} bits; a config integer may have at most "
                                 f"{MAX_INT_BITS}")
        elif isinstance(op, ast.Mod) and isinstance(a, (str, bytes)):
            raise UnsupportedConfigError(f"line {self.line}: string formatting with % is not allowed in a config")

    def _Constant(self, n):
        return n.value

    def _Name(self, n):
        if n.id in ("True", "False", "None"):
            return {"True": True, "False": False, "None": None}[n.id]
        if n.id not in self.env:
            raise UnsupportedConfigError(f"line {n.lineno}: name {n.id!r} is not defined")
        return self.env[n.id]

    def _List(self, n):
        return [self(e) for e in n.elts]

    def _Tuple(self, n):
        return tuple(self(e) for e in n.elts)

    def _Dict(self, n):
        out = {}
        for k, v in zip(n.keys, n.values):
            if k is None:
                out.update(self(v))
            else:
                out[self(k)] = self(v)
        return out

    def _BinOp(self, n):
        op = _BINOPS.get(type(n.op))
        if op is None:
            raise UnsupportedConfigError(f"line {n.lineno}: operator {type(n.op).__name__} not allowed")
        left, right = self(n.left), self(n.right)
        self.check_binop(n.op, left, right, _short(n))
        return op(left, right)

    def _UnaryOp(self, n):
        op = _UNOPS.get(type(n.op))
        if op is None:
            raise UnsupportedConfigError(f"line {n.lineno}: operator {type(n.op).__name__} not allowed")
        return op(self(n.operand))

    def _Compare(self, n):
        left = self(n.left)
        for op, comp in zip(n.ops, n.comparators):
            fn = _CMPOPS.get(type(op))
            if fn is None:
                raise UnsupportedConfigError(f"line {n.lineno}: comparison not allowed")
            right = self(comp)
            self.charge(self.size(left) + self.size(right))
            if not fn(left, right):
                return False
            left = right
        return True

    def _BoolOp(self, n):
        values = [self(v) for v in n.values]
        return all(values) if isinstance(n.op, ast.And) else any(values)

    def _IfExp(self, n):
        return self(n.body) if self(n.test) else self(n.orelse)

    def _Subscript(self, n):
        return self(n.value)[self(n.slice)]

    def _Slice(self, n):
        return slice(*(self(x) if x is not None else None for x in (n.lower, n.upper, n.step)))

    def _Call(self, n):
        if not isinstance(n.func, ast.Name) or n.func.id not in _CALLS:
            name = ast.unparse(n.func)
            raise UnsupportedConfigError(f"line {n.lineno}: call to {name}() is not allowed")
        args = [self(a) for a in n.args]
        kwargs = {}
        for kw in n.keywords:
            if kw.arg is None:
                kwargs.update(self(kw.value))
            else:
                kwargs[kw.arg] = self(kw.value)
        name = n.func.id
        for a in args:
            if isinstance(a, (list, tuple, dict, str, bytes)):
                self.charge(len(a))
        if name == "sum":
            return self._sum(n, *args, **kwargs)
        if name == "round" and len(args) > 1 and isinstance(args[1], int) and abs(args[1]) > MAX_ROUND_DIGITS:
            raise self.limit(f"{_short(n)}: round() to more than {MAX_ROUND_DIGITS} digits")
        return _CALLS[name](*args, **kwargs)

    def _sum(self, n: ast.Call, iterable, start=0):
        """``sum`` with every addition checked as ``+`` is (numbers: at once, their bits checked after)."""
        if isinstance(start, (int, float)) and all(type(x) in (int, float, bool) for x in iterable):
            return sum(iterable, start)
        total = start
        for item in iterable:
            self.check_binop(ast.Add(), total, item, _short(n))
            total = total + item
            self.size(total)
        return total


def parse_config_text(text: str) -> dict[str, Any]:
    """Module-level names of an mmcv-style config, evaluated without executing code (within
    the limits of the module docstring: over one is a :class:`ConfigLimitError`)."""
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_TEXT_BYTES:
        raise ConfigLimitError(f"config text is {size} bytes; a config may be at most {MAX_TEXT_BYTES} bytes")
    try:
        tree = ast.parse(text)
    except SyntaxError as exc:
        raise UnsupportedConfigError(f"config is not valid Python: {exc}") from None
    except (RecursionError, MemoryError, ValueError) as exc:
        raise ConfigLimitError(f"config text is nested too deeply to parse ({type(exc).__name__})") from None
    env: dict[str, Any] = {}
    ev = _Evaluator(env)
    for stmt in tree.body:
        if isinstance(stmt, ast.Assign):
            try:
                value = ev(stmt.value)
            except ConfigLimitError:
                raise
            except RecursionError:
                raise ev.limit("expressions nested too deeply to evaluate") from None
            except MemoryError:
                raise ev.limit("out of memory while evaluating") from None
            except (UnsupportedConfigError, TypeError, KeyError, IndexError, ZeroDivisionError, ValueError,
                    OverflowError) as exc:
                value = _Opaque(str(exc))
            for target in stmt.targets:
                _bind(env, target, value)
        elif isinstance(stmt, (ast.Import, ast.ImportFrom)):
            for alias in stmt.names:
                env[(alias.asname or alias.name).split(".")[0]] = _Opaque(f"import {alias.name}")
        elif isinstance(stmt, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)):
            env[stmt.name] = _Opaque(f"definition of {stmt.name}")
        elif isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant):
            continue
        else:
            for name in _assigned_names(stmt):
                env[name] = _Opaque(f"line {stmt.lineno}: {type(stmt).__name__} statement")
    return env


def _bind(env: dict, target: ast.AST, value: Any) -> None:
    if isinstance(target, ast.Name):
        env[target.id] = value
    elif isinstance(target, (ast.Tuple, ast.List)):
        if isinstance(value, _Opaque):
            for t in target.elts:
                _bind(env, t, value)
        else:
            for t, v in zip(target.elts, value):
                _bind(env, t, v)


def _assigned_names(stmt: ast.AST) -> list[str]:
    return [n.id for n in ast.walk(stmt) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)]


def _need(d: Any, key: str, where: str) -> Any:
    if isinstance(d, _Opaque):
        raise UnsupportedConfigError(f"{where} could not be evaluated: {d.why}")
    if not isinstance(d, dict) or key not in d:
        raise UnsupportedConfigError(f"{where}.{key} is missing")
    v = d[key]
    if isinstance(v, _Opaque):
        raise UnsupportedConfigError(f"{where}.{key} could not be evaluated: {v.why}")
    return v


def _expect(value: Any, allowed: tuple, what: str) -> None:
    if value not in allowed:
        raise UnsupportedConfigError(f"{what}={value!r} is not supported (supported: {list(allowed)})")


def _tuplify(v):
    return tuple(_tuplify(x) for x in v) if isinstance(v, (list, tuple)) else v


def _find_transform(pipeline: Any, type_name: str) -> dict | None:
    if not isinstance(pipeline, list):
        return None
    for t in pipeline:
        if isinstance(t, dict):
            if t.get("type") == type_name:
                return t
            inner = _find_transform(t.get("transforms"), type_name)
            if inner is not None:
                return inner
    return None


def _image_settings(env: dict, num_cams: int, overrides: dict) -> dict:
    av2 = num_cams == 7 or "AV2" in str(env.get("dataset_type", ""))
    pipeline = env.get("test_pipeline")
    scale_t = _find_transform(pipeline, "RandomScaleImageMultiViewImage")
    scale = float(scale_t["scales"][0]) if scale_t else (0.3 if av2 else 0.5)
    if av2:
        source = (2048, 2048)
    else:
        flip = _find_transform(pipeline, "MultiScaleFlipAug3D")
        w, h = flip["img_scale"] if flip and "img_scale" in flip else (1600, 900)
        source = (int(h), int(w))
    pad = _find_transform(pipeline, "PadMultiViewImage")
    divisor = int(pad.get("size_divisor", 32)) if pad else 32
    source = tuple(overrides.pop("source_image_size", source))
    scale = float(overrides.pop("image_scale", scale))
    out = dict(source_image_size=source, image_scale=scale,
               image_size=tuple(overrides.pop("image_size", padded_size(source, scale, divisor))),
               camera_names=AV2_CAMERAS if av2 else NUSCENES_CAMERAS, image_pad_rgb=AV2_PAD_RGB if av2 else None)
    norm = env.get("img_norm_cfg")
    if isinstance(norm, dict):
        if not norm.get("to_rgb", True):
            raise UnsupportedConfigError("img_norm_cfg.to_rgb=False is not supported (the model expects RGB)")
        out["img_mean"] = tuple(float(x) for x in norm["mean"])
        out["img_std"] = tuple(float(x) for x in norm["std"])
    return out


_DETECTOR_HEADS = {"MapTR": ("MapTRHead",), "MapTRv2": ("MapTRv2Head",)}


def _collects(pipeline: Any, key: str) -> bool:
    """Whether a pipeline's ``CustomCollect3D`` keeps ``key`` (e.g. ``gt_depth``)."""
    collect = _find_transform(pipeline, "CustomCollect3D")
    return bool(collect) and key in (collect.get("keys") or ())


def config_from_official(path_or_text: str | Path, name: str | None = None,
                         **overrides) -> ADMapConfig:
    """Map an official ADMap or MapTRv2 config file (path or text) onto :class:`ADMapConfig`.

    ADMap: ``model.type='MapTR'`` with ADMap's ``MapTRHead`` (IIA decoder layers, FastPN
    neck when ``use_fast_perception_neck``). MapTRv2: ``model.type='MapTRv2'`` with
    ``MapTRv2Head`` (decoupled decoder layers, no neck). Both may carry one-to-many queries,
    ``aux_seg`` heads and (MapTRv2) 3-D points. Depth supervision: ADMap's
    ``model.use_depth_loss``; MapTRv2 computes the depth loss whenever the train pipeline
    collects ``gt_depth``. ``overrides`` replace fields after mapping (e.g. ``image_size``
    when the config has no test pipeline).
    """
    text, stem = _read(path_or_text)
    env = parse_config_text(text)
    model = _need(env, "model", "config")
    detector = model.get("type")
    _expect(detector, tuple(_DETECTOR_HEADS), "model.type")
    modality = {"fusion": "fusion", "vision": "camera"}.get(model.get("modality", "vision"))
    if modality is None:
        raise UnsupportedConfigError(f"model.modality={model.get('modality')!r} is not supported "
                                     "(supported: ['fusion', 'vision'])")

    bb = _need(model, "img_backbone", "model")
    _expect(bb.get("type"), ("ResNet",), "model.img_backbone.type")
    _expect(bb.get("depth"), (18, 34, 50, 101, 152), "model.img_backbone.depth")
    _expect(tuple(bb.get("out_indices", (3,))), ((3,),), "model.img_backbone.out_indices")
    _expect(bb.get("style", "pytorch"), ("pytorch",), "model.img_backbone.style")
    if bb.get("dcn") is not None:
        raise UnsupportedConfigError("model.img_backbone.dcn is not supported")
    neck = _need(model, "img_neck", "model")
    _expect(neck.get("type"), ("FPN",), "model.img_neck.type")
    _expect(neck.get("num_outs", 1), (1,), "model.img_neck.num_outs")

    head = _need(model, "pts_bbox_head", "model")
    _expect(head.get("type"), _DETECTOR_HEADS[detector], "model.pts_bbox_head.type")
    maptrv2 = detector == "MapTRv2"
    use_mpn = False if maptrv2 else bool(head.get("use_fast_perception_neck", False))
    tr = _need(head, "transformer", "model.pts_bbox_head")
    _expect(tr.get("type"), ("MapTRPerceptionTransformer",), "transformer.type")
    embed = int(_need(tr, "embed_dims", "transformer"))
    enc = _need(tr, "encoder", "transformer")
    _expect(enc.get("type"), ("LSSTransform",), "transformer.encoder.type")
    for key in ("pc_range", "voxel_size", "dbound", "in_channels", "out_channels"):
        _need(enc, key, "transformer.encoder")
    dec = _need(tr, "decoder", "transformer")
    _expect(dec.get("type"), ("MapTRDecoder",), "transformer.decoder.type")
    _need(head, "num_vec_one2one", "model.pts_bbox_head")
    if use_mpn:
        _expect(_need(head, "neck", "model.pts_bbox_head").get("type"), ("FastPN",),
                "model.pts_bbox_head.neck.type")
    _need(head, "bbox_coder", "model.pts_bbox_head")
    try:
        hk = head_kwargs(head)
        training = head_training_settings(head)
        lss = lss_kwargs(enc)
    except (ValueError, KeyError, TypeError) as exc:
        raise UnsupportedConfigError(f"model.pts_bbox_head: {exc}") from None
    fpn = hk["neck"]
    num_cams = int(tr.get("num_cams", 6))

    map_classes = env.get("map_classes", MAP_CLASSES)
    num_classes = hk["num_classes"]
    if isinstance(map_classes, _Opaque) or len(map_classes) != num_classes:
        map_classes = MAP_CLASSES[:num_classes] if num_classes <= 3 else \
            tuple(f"class_{i}" for i in range(num_classes))

    if maptrv2:
        use_depth_loss = _collects(env.get("train_pipeline"), "gt_depth")
    else:
        use_depth_loss = bool(model.get("use_depth_loss", False))
    if lss["in_channels"] != embed or lss["out_channels"] != embed:
        raise UnsupportedConfigError("transformer.encoder in_channels / out_channels must equal embed_dims")
    depthnet = lss["depthnet_cfg"]
    fields: dict[str, Any] = dict(
        name=name or stem, modality=modality, class_names=tuple(map_classes),
        resnet_depth=int(bb["depth"]), resnet_base_channels=int(bb.get("base_channels", 64)), embed_dims=embed,
        feat_down_sample=int(lss["feat_down_sample"]),
        pc_range=_tuplify([float(x) for x in lss["pc_range"]]),
        lss_voxel_size=_tuplify([float(x) for x in lss["voxel_size"]]),
        dbound=_tuplify([float(x) for x in lss["dbound"]]),
        lss_downsample=int(lss["downsample"]),
        depthnet_dcn=bool(depthnet["use_dcn"]), aspp_mid_channels=int(depthnet["aspp_mid_channels"]),
        bev_h=int(hk["bev_h"]), bev_w=int(hk["bev_w"]), use_mpn=use_mpn,
        decoder_layer="decoupled" if hk["layer_type"] == DECOUPLED_LAYER else "admap",
        num_heads=int(hk["num_heads"]), ffn_dims=int(hk["ffn_dims"]),
        num_decoder_layers=int(hk["num_layers"]), num_vec=int(hk["num_vec"]), num_pts=int(hk["num_pts"]),
        num_vec_one2many=int(hk["num_vec_one2many"]), code_size=int(hk["code_size"]),
        aux_bev_seg=bool(hk["aux_bev_seg"]), aux_pv_seg=bool(hk["aux_pv_seg"]),
        seg_classes=int(hk["seg_classes"]), use_depth_loss=use_depth_loss,
        loss_depth_weight=float(lss["loss_depth_weight"]),
        msda_points=int(hk["msda_points"]), dropout=float(hk["dropout"]),
        post_center_range=_tuplify([float(x) for x in hk["post_center_range"]]),
        max_num=int(hk["max_num"]), **training,
    )
    if fpn is not None:
        fields.update(mpn_out_channels=_tuplify(fpn["out_channels"]), mpn_layer_nums=_tuplify(fpn["layer_nums"]),
                      mpn_layer_strides=_tuplify(fpn["layer_strides"]), mpn_test_mode=bool(fpn["test_mode"]))
    if hk["embed_dims"] != embed:
        raise UnsupportedConfigError("the decoder's embed_dims must equal transformer.embed_dims")
    if int(head.get("in_channels", embed)) != embed or (fpn is not None and int(fpn["in_channels"]) != embed):
        raise UnsupportedConfigError("pts_bbox_head.in_channels and neck.in_channels must equal embed_dims")
    if int(neck.get("out_channels", embed)) != embed:
        raise UnsupportedConfigError("img_neck.out_channels must equal transformer.embed_dims")
    if modality == "fusion":
        fields.update(_lidar_fields(model, tr))
    fields.update(_image_settings(env, num_cams, overrides))
    if len(fields["camera_names"]) != num_cams:
        fields["camera_names"] = tuple(f"CAM_{i}" for i in range(num_cams))
    fields.update(overrides)
    try:
        cfg = ADMapConfig(**fields)
    except (TypeError, ValueError) as exc:
        raise UnsupportedConfigError(f"inconsistent config: {exc}") from None
    if cfg.fusion:
        fuser_in = _tuplify(tr["fuser"].get("in_channels", ()))
        if fuser_in != (embed, cfg.lidar_bev_channels):
            raise UnsupportedConfigError(
                f"transformer.fuser.in_channels={list(fuser_in)} must be [embed_dims, lidar BEV channels] = "
                f"[{embed}, {cfg.lidar_bev_channels}]")
    return cfg


def _lidar_fields(model: dict, tr: dict) -> dict:
    le = _need(model, "lidar_encoder", "model")
    vox = _need(le, "voxelize", "model.lidar_encoder")
    if vox.get("max_num_points", -1) <= 0:
        raise UnsupportedConfigError("dynamic voxelization (max_num_points <= 0) is not supported")
    enc = _need(le, "backbone", "model.lidar_encoder")
    _expect(enc.get("type"), ("SparseEncoder",), "lidar_encoder.backbone.type")
    _expect(enc.get("block_type", "conv_module"), ("basicblock",), "lidar_encoder.backbone.block_type")
    _expect(tuple(enc.get("order", ("conv", "norm", "act"))), (("conv", "norm", "act"),),
            "lidar_encoder.backbone.order")
    mv = vox.get("max_voxels", 20000)
    mv = (int(mv), int(mv)) if isinstance(mv, (int, float)) else (int(mv[0]), int(mv[1]))
    out = dict(
        lidar_range=_tuplify([float(x) for x in vox["point_cloud_range"]]),
        lidar_voxel_size=_tuplify([float(x) for x in vox["voxel_size"]]),
        lidar_in_channels=int(enc["in_channels"]), max_points_per_voxel=int(vox["max_num_points"]),
        max_voxels=mv, sparse_shape=_tuplify(enc["sparse_shape"]),
        sparse_base_channels=int(enc.get("base_channels", 16)),
        sparse_output_channels=int(enc.get("output_channels", 128)),
        sparse_encoder_channels=_tuplify(enc["encoder_channels"]),
        sparse_encoder_paddings=_tuplify(enc["encoder_paddings"]),
    )
    fuser = _need(tr, "fuser", "transformer")
    _expect(fuser.get("type"), ("ConvFuser",), "transformer.fuser.type")
    return out


def _read(path_or_text: str | Path) -> tuple[str, str]:
    if isinstance(path_or_text, Path) or ("\n" not in str(path_or_text) and
                                          str(path_or_text).endswith(".py")):
        p = Path(path_or_text)
        if not p.exists():
            raise FileNotFoundError(f"config file not found: {p}")
        if p.stat().st_size > MAX_TEXT_BYTES:
            raise ConfigLimitError(f"{p}: config file is {p.stat().st_size} bytes; a config may be at most "
                                   f"{MAX_TEXT_BYTES} bytes")
        return p.read_text(), p.stem
    return str(path_or_text), "official"
