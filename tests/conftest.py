import shutil
from dataclasses import replace
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


@pytest.fixture
def config_copy(tmp_path: Path) -> Path:
    """A writable copy of configs/ so a test can break one file."""
    dst = tmp_path / "configs"
    shutil.copytree(CONFIGS, dst)
    shutil.copytree(REPO / "models", tmp_path / "models")  # the systems' network weights
    return dst


def with_perception(cfg, **changes):
    """A loaded system config with some `perception:` parameters changed."""
    return replace(cfg, system=cfg.system.model_copy(update={
        "perception": cfg.system.perception.model_copy(update=changes)}))
