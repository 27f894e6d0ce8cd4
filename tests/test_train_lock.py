"""The ``train`` extra's lock (``requirements/lock-train.txt``, ``make lock``): the dependency lock plus
what lerobot-train needs beyond it, every pin with its hashes, agreeing with pyproject.toml."""

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from test_lock import PYPROJECT, locked


def test_the_train_lock_adds_accelerate_without_changing_any_package():
    base, train = locked("lock.txt"), locked("lock-train.txt")
    assert set(base) < set(train) and all(train[name] == pin for name, pin in base.items())
    for text in PYPROJECT["optional-dependencies"]["train"]:
        requirement = Requirement(text)
        version, hashes = train[canonicalize_name(requirement.name)]
        assert requirement.specifier.contains(version) and hashes and all(len(h) == 64 for h in hashes)
