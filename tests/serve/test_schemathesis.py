"""The service contract, fuzzed: schemathesis against the running service's own OpenAPI schema.

One ``python -m serve`` subprocess (tiny fusion model, the small limits of the other serve
tests) on a free loopback port; its ``/openapi.json`` is loaded with
``schemathesis.openapi.from_url`` and every operation in it (``/predict``, ``/healthz``,
``/readyz``, ``/v1/model`` and whatever else the app declares) runs schemathesis's examples,
coverage and fuzzing phases, positive and negative data, with a bounded, derandomized
Hypothesis budget, so a run is reproducible and the module stays within a few minutes.

Checks on every response:

* ``not_a_server_error``: no 5xx, whatever is sent;
* ``status_code_conformance``, ``content_type_conformance``, ``response_headers_conformance``,
  ``response_schema_conformance``: the status is one the operation documents, and the body is
  JSON of the documented model (``ErrorResponse`` for errors);
* ``negative_data_rejection``: data that violates the schema is refused with a 4xx;
* :func:`error_names_the_field` (ours): every 4xx body is ``{"error": {code, field, message[,
  expected]}}`` and ``field`` names something the client can act on: a part of the frame, a path
  inside the calibration, a query parameter, or the request itself (``body``, ``content-type``,
  ``content-length``). Errors about no field of the frame still carry the key, with the request
  element they are about: 401 ``authorization`` (the header), 404/405 ``path`` (the request
  line), 503 ``server``; they are accepted only with exactly that name and status. A bare
  ``request`` (a validation error that lost its location) is a failure.

``positive_data_acceptance`` is not used: JSON Schema cannot say "a decodable JPEG" or "a rotation
matrix", so schema-valid frames are mostly refused with 422, by design. To get past the image
checks at all, JPEG/PNG parts and the points part are drawn from strategies registered for their
media types (``schemathesis.openapi.media_type``: real images of many sizes and formats, some
truncated or with a corrupted header, and float32 point clouds including NaN/inf and huge values)
instead of random bytes; the calibration part is generated from the schema, which describes it
as a JSON object (shapes, fx, fy > 0, constant last rows), with a valid example.

Operations are driven through the Python API (``operation.as_strategy`` under Hypothesis
``given``, the coverage and examples phases' case generators) rather than
``schemathesis.pytest.from_fixture``, whose lazy loader sets pytest's ``Function._nodeid``,
gone in pytest 9.2 (AttributeError). schemathesis is in the ``test`` extra: a missing install
fails this module (no importorskip).
"""
from __future__ import annotations

import collections
import copy
import re
import struct
import time

import cv2
import httpx
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from serve.predictor import CALIBRATION_PART, POINTS_PART
from tests.serve.support import FUSION_LIMITS, free_port, running, serve_cmd, server_env

MAX_EXAMPLES = 100          # cases per operation and generation mode
EXAMPLE_DRAWS = 200         # cases per schema example (the other parts drawn)
TIME_BUDGET_S = 120         # after this, remaining cases are counted but not sent
REQUEST_TIMEOUT_S = 30
REQUEST_FIELDS = {"body", "content-type", "content-length"}
# schemathesis's default for negative_data_rejection, and 413
NEGATIVE_DATA_REJECTED = ["400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428", "429", "5xx"]
# status -> the only field name such an error may carry (no part or parameter applies)
NON_FIELD_ERRORS = {401: "authorization", 404: "path", 405: "path", 503: "server"}
CALIBRATION_PATH = re.compile(r"calibration(\.lidar2ego|\.cameras(\.[^.]+(\.(intrinsics|camera2ego))?)?)?")


# ---------------------------------------------------------------- content of the binary parts

def _image(fmt: str, h: int, w: int, channels: int, seed: int, depth16: bool = False) -> bytes:
    """Noise for small images; a flat colour for big ones (small files, cheap to encode)."""
    rng = np.random.default_rng(seed)
    dtype = np.uint16 if depth16 else np.uint8
    shape = (h, w) if channels == 1 else (h, w, channels)
    top = 65535 if depth16 else 255
    img = rng.integers(0, top, size=shape, dtype=dtype) if h * w <= 4096 else np.full(shape, seed * 40, dtype)
    return cv2.imencode("." + fmt, img)[1].tobytes()


@st.composite
def image_bytes(draw, fmt: str) -> bytes:
    """A real JPEG/PNG of a random (sometimes extreme) size, sometimes damaged."""
    # Hypothesis leans towards the first choice of a sampled_from, so the ordinary one comes first
    if draw(st.sampled_from(["small"] * 7 + ["odd size"])) == "small":
        h, w = draw(st.integers(1, 48)), draw(st.integers(1, 48))
    else:   # sizes that test the resize rule: source size, half of it, a dot, slivers
        h, w = draw(st.sampled_from([(900, 1600), (450, 800), (1, 1), (2, 1500), (1, 3000), (3000, 1)]))
    channels = draw(st.sampled_from([1, 3, 4] if fmt == "png" else [1, 3]))
    depth16 = fmt == "png" and draw(st.booleans())
    data = _image(fmt, h, w, channels, draw(st.integers(0, 3)), depth16)
    damage = draw(st.sampled_from(["none"] * 28 + ["truncate", "append", "flip", "header_size"]))
    if damage == "truncate":
        data = data[:draw(st.integers(0, len(data) - 1))]
    elif damage == "append":
        data += draw(st.binary(max_size=64))
    elif damage == "flip":
        i = draw(st.integers(0, len(data) - 1))
        data = data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]
    elif damage == "header_size":   # the header claims another size than the pixels have
        size = draw(st.tuples(st.integers(0, 1 << 31), st.integers(0, 1 << 31)) if fmt == "png"
                    else st.tuples(st.integers(0, 65535), st.integers(0, 65535)))
        if fmt == "png":
            data = data[:16] + struct.pack(">II", *size) + data[24:]
        else:
            sof = next((m.start() for m in re.finditer(rb"\xff[\xc0\xc1\xc2]", data)), None)
            if sof is not None:
                data = data[:sof + 5] + struct.pack(">HH", *size) + data[sof + 9:]
    return data


def point_bytes() -> st.SearchStrategy[bytes]:
    """float32 N x 5 clouds: in range, anything float32 can hold (NaN, inf, 3e38), or not N x 5."""
    shape = st.tuples(st.integers(0, 40), st.just(5))
    return st.one_of(
        hnp.arrays(np.dtype("<f4"), shape, elements=st.floats(-60, 60, width=32)).map(np.ndarray.tobytes),
        hnp.arrays(np.dtype("<f4"), shape, elements=st.floats(width=32)).map(np.ndarray.tobytes),
        st.binary(max_size=203),
    )


MEDIA_TYPES = {"image/jpeg": image_bytes("jpg"), "image/png": image_bytes("png"),
               "application/octet-stream": point_bytes()}


# ---------------------------------------------------------------- our check

@schemathesis.check
def error_names_the_field(ctx, response, case) -> None:
    """Every 4xx is ``{"error": {code, field, message[, expected]}}`` naming the field at fault."""
    status = response.status_code
    if not 400 <= status < 500:
        return None
    assert response.headers.get("content-type", [""])[0].startswith("application/json"), \
        f"{status} is not JSON: {response.headers.get('content-type')}"
    body = response.json()
    assert isinstance(body, dict), f"{status} body is not {{'error': ...}}: {body!r}"
    assert set(body) == {"error"}, f"{status} body is not {{'error': ...}}: {body!r}"
    err = body["error"]
    assert isinstance(err, dict), err
    assert {"code", "field", "message"} <= set(err) <= {"code", "field", "message", "expected"}, err
    assert all(isinstance(err[k], str) and err[k] for k in ("code", "field", "message")), err
    field = err["field"]
    if status in NON_FIELD_ERRORS:
        assert field == NON_FIELD_ERRORS[status], f"{status} should name {NON_FIELD_ERRORS[status]!r}: {err}"
        return None
    assert err.get("expected") or status in (400, 408), f"{status} without 'expected': {err}"
    sent_parts = set(case.body) if isinstance(case.body, dict) else set()
    body_schema = case.operation.body[0].definition["schema"] if case.operation.body else {}
    documented_parts = set(body_schema.get("properties", {}))
    query = {p.name for p in case.operation.query}
    ok = (field in REQUEST_FIELDS or field in documented_parts or field in sent_parts or field in query
          or CALIBRATION_PATH.fullmatch(field) is not None)
    assert ok, f"{status} names {field!r}, which is no part, calibration path, parameter or request field: {err}"
    return None


CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance,
          response_schema_conformance, negative_data_rejection, error_names_the_field]


# ---------------------------------------------------------------- server, schema, statistics

@pytest.fixture(scope="module")
def fuzz_server(fusion_model, tmp_path_factory):
    """A server of its own, so the fuzzing cannot disturb the session servers' other tests; the
    limits of those, but a body timeout no loaded machine reaches (slow bodies are test_inputs')."""
    port = free_port()
    log = tmp_path_factory.mktemp("serve_logs") / "fuzz_server.log"
    env = server_env(**{**FUSION_LIMITS, "ADMAP_BODY_TIMEOUT_S": 60})
    with running(serve_cmd(fusion_model, port), env, log, port) as srv:
        yield srv


class Stats:
    def __init__(self):
        self.start = time.monotonic()
        self.cases = collections.Counter()       # operation -> cases sent
        self.unsent = collections.Counter()      # operation -> cases left out after TIME_BUDGET_S
        self.outcomes = collections.Counter()    # (operation, phase, mode, status, code, field, message)

    def record(self, case, response) -> None:
        err = {}
        if response.status_code >= 400 and "json" in response.headers.get("content-type", [""])[0]:
            err = response.json().get("error", {})
        meta = case.meta
        self.outcomes[(case.operation.label, meta.phase.name.value if meta else "-",
                       meta.generation.mode.value if meta else "-", response.status_code, err.get("code", ""),
                       err.get("field", ""), err.get("message", "")[:70])] += 1

    def report(self) -> str:
        lines = [f"schemathesis: {sum(self.cases.values())} cases in {time.monotonic() - self.start:.0f} s, "
                 f"{sum(self.unsent.values())} left out over the {TIME_BUDGET_S} s budget"]
        for op in sorted(self.cases):
            lines.append(f"  {op}: {self.cases[op]} sent, {self.unsent[op]} left out")
        for key, n in sorted(self.outcomes.items(), key=lambda kv: (kv[0][0], -kv[1])):
            lines.append(f"    {n:5d}  {' '.join(str(k) for k in key)}")
        return "\n".join(lines)


@pytest.fixture(scope="module")
def fuzz_stats():
    """What was sent and answered; printed at the end of the module (``pytest -s`` shows it)."""
    stats = Stats()
    yield stats
    print("\n" + stats.report())


@pytest.fixture(scope="module")
def api_schema(fuzz_server):
    from schemathesis.core.media_types import MEDIA_TYPE_STRATEGIES

    before = dict(MEDIA_TYPE_STRATEGIES)
    for media_type, strategy in MEDIA_TYPES.items():
        schemathesis.openapi.media_type(media_type, strategy)
    # the defaults (not a schemathesis.toml of the working directory), but for what counts as
    # refusing invalid data: 413 (an image header over the pixel limit) does too
    config = schemathesis.Config.from_dict({"checks": {"negative_data_rejection": {
        "expected-statuses": NEGATIVE_DATA_REJECTED}}})
    schema = schemathesis.openapi.from_url(fuzz_server.url + "/openapi.json", config=config, timeout=30)
    yield schema
    # (the serializers media_type() registered alongside send bytes as they are, like the defaults)
    MEDIA_TYPE_STRATEGIES.clear()
    MEDIA_TYPE_STRATEGIES.update(before)


def test_schema_lists_every_route(fuzz_server, api_schema):
    """The schema the fuzzing walks covers the routes the service answers."""
    spec = httpx.get(fuzz_server.url + "/openapi.json", timeout=30).json()
    labels = {f"{m.upper()} {p}" for p, ops in spec["paths"].items() for m in ops}
    assert {"POST /predict", "GET /healthz", "GET /readyz", "GET /v1/model"} <= labels
    ops = {r.ok().label for r in api_schema.get_all_operations()}
    assert ops == labels


def _operations(api_schema) -> list:
    ops = []
    for result in api_schema.get_all_operations():
        ops.append(result.ok())     # an operation schemathesis cannot read is an error of the schema
    return ops


def _has_inputs(operation) -> bool:
    return bool(operation.body or operation.query or operation.headers or operation.path_parameters
                or operation.cookies)


def _send(case, fuzz_server, fuzz_stats) -> None:
    """Send one case and run :data:`CHECKS` on the answer (raises on a failed check)."""
    op = case.operation.label
    if time.monotonic() - fuzz_stats.start > TIME_BUDGET_S:
        fuzz_stats.unsent[op] += 1
        return
    fuzz_stats.cases[op] += 1
    try:
        response = case.call_and_validate(checks=CHECKS, timeout=REQUEST_TIMEOUT_S)
    finally:
        assert fuzz_server.alive(), "the server died"
    fuzz_stats.record(case, response)


def _run(strategy, max_examples: int, fuzz_server, fuzz_stats) -> None:
    """``max_examples`` cases of ``strategy``, each sent and checked; Hypothesis derandomized, so
    a run is the same every time; no shrinking (a failure is reported with its curl command)."""

    @settings(max_examples=max_examples, deadline=None, derandomize=True, database=None, print_blob=False,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def fuzz(case):
        _send(case, fuzz_server, fuzz_stats)

    fuzz()


def test_coverage_phase(api_schema, fuzz_server, fuzz_stats, subtests):
    """schemathesis's coverage phase, as ``schemathesis run`` starts: deterministic boundary
    values, each required part left out, wrong types, unsupported methods and media types.
    (Its driver has no public Python API; this is the one the engine uses.)"""
    from schemathesis.generation.drivers import CoverageGenerator
    from schemathesis.generation.feedback import FeedbackSources
    from schemathesis.generation.overrides import Override

    for operation in _operations(api_schema):
        with subtests.test(operation=operation.label):
            generation = api_schema.config.generation_for(operation=operation, phase="coverage")
            for case in CoverageGenerator(operation=operation, generation_modes=list(GenerationMode),
                                          generation_config=generation, auth_storage=None, override=Override(),
                                          feedback=FeedbackSources()):
                _send(case, fuzz_server, fuzz_stats)


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=lambda m: m.value)
def test_fuzz_every_operation(api_schema, fuzz_server, fuzz_stats, subtests, mode):
    """Every operation of the schema, schema-valid (positive) or schema-violating (negative) data."""
    for operation in _operations(api_schema):
        if mode.is_negative and not _has_inputs(operation):
            continue    # nothing to make invalid: Hypothesis would find no case at all
        with subtests.test(operation=operation.label):
            _run(operation.as_strategy(generation_mode=mode), MAX_EXAMPLES, fuzz_server, fuzz_stats)


def _numbers(node, path=()):
    """Paths of the numbers in a JSON value."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _numbers(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _numbers(v, (*path, i))
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        yield path


@st.composite
def example_frames(draw, example_case):
    """The schema's example frame (its valid calibration) with every camera and the points drawn
    from the media-type strategies, and now and then one calibration number replaced by an
    extreme one (huge, tiny, negative, an integer beyond float64)."""
    case = draw(example_case)
    body = dict(case.body)
    for name, prop in case.operation.body[0].definition["schema"]["properties"].items():
        if name == POINTS_PART:
            body[name] = draw(point_bytes())
        elif prop.get("format") == "binary":
            body[name] = draw(image_bytes(draw(st.sampled_from(["jpg", "png"]))))
    if isinstance(body.get(CALIBRATION_PART), dict) and draw(st.sampled_from([False, False, True])):
        cal = copy.deepcopy(body[CALIBRATION_PART])
        *where, last = draw(st.sampled_from(sorted(_numbers(cal), key=str)))
        node = cal
        for key in where:
            node = node[key]
        node[last] = draw(st.one_of(st.floats(allow_nan=False, allow_infinity=False),
                                    st.sampled_from([1e-300, -1e-300, 1e300, 1e-12, 1e38, 4e38, 0, -1, 10 ** 400]),
                                    st.integers(-(2 ** 80), 2 ** 80)))
        body[CALIBRATION_PART] = cal
    case.body = body
    threshold = draw(st.one_of(st.none(), st.floats(0, 1)))
    if threshold is not None:
        case.query = {**(case.query or {}), "score_threshold": threshold}
    return case


def test_schema_examples_filled_in(api_schema, fuzz_server, fuzz_stats, subtests):
    """The schema's own examples (the valid calibration), the other parts drawn: frames that get
    through every check to the model, with odd images, point clouds and calibration numbers."""
    predict = api_schema["/predict"]["POST"]
    assert predict.get_strategies_from_examples(fill_missing=True), "the /predict schema lost its example"
    for operation in _operations(api_schema):
        for i, strategy in enumerate(operation.get_strategies_from_examples(fill_missing=True)):
            with subtests.test(operation=operation.label, example=i):
                if operation.body:
                    strategy = example_frames(strategy)
                _run(strategy, EXAMPLE_DRAWS, fuzz_server, fuzz_stats)


def test_server_after_fuzzing(fuzz_server, fuzz_stats):
    """Runs last: the process is up, every admitted frame left the queue (error paths included),
    and it counted as served exactly the 200s the fuzzing got."""
    assert fuzz_server.alive()
    ready = httpx.get(fuzz_server.url + "/readyz", timeout=10)
    assert ready.status_code == 200, ready.text
    ok = sum(n for key, n in fuzz_stats.outcomes.items() if key[0] == "POST /predict" and key[3] == 200)
    assert ready.json()["in_flight"] == 0, (ready.json(), ok)
    assert ready.json()["served"] == ok, (ready.json(), ok)
    assert ok > 0, "no fuzzed frame got through to the model: the fuzzing only saw the door"
