"""The test suite; its layout mirrors the admap package."""
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def built_once(build):
    """``build(key)`` memoised for the life of the returned function: what a module-scoped fixture
    returns so that each test of the module shares one build per key."""
    built: dict = {}

    def get(key):
        if key not in built:
            built[key] = build(key)
        return built[key]
    return get
