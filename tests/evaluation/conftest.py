"""Fixtures of the Ray and shard / merge tests: a six-frame official-layout nuScenes set and the
single-process run over it that both compare against."""
import pytest

from tests.evaluation.support import reference, six_frames


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return six_frames(tmp_path_factory.mktemp("six_nuscenes"))


@pytest.fixture(scope="module")
def ref(fusion_model, tiny, tmp_path_factory):
    return reference(fusion_model, tiny, tmp_path_factory.mktemp("reference"))
