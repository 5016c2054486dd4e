"""The checkpoint the systems ship with: loads safely, matches its model card, and the
`cell eval segmentation` command measures it end to end."""

import hashlib
import json
import re
import subprocess
import sys

import numpy as np
import torch

from perception.dataset import CLASSES
from perception.nn import PolicyNet
from tests.conftest import REPO

WEIGHTS = REPO / "models" / "boxes" / "policy.pt"
CARD = REPO / "models" / "boxes" / "MODEL_CARD.md"


def test_checkpoint_is_small_loads_with_weights_only_and_matches_its_card():
    assert WEIGHTS.stat().st_size <= 10 * 1024 * 1024
    torch.load(WEIGHTS, weights_only=True)  # raises if the file needed pickled code
    digest = hashlib.sha256(WEIGHTS.read_bytes()).hexdigest()
    assert re.search(rf"sha256[^\n]*{digest}", CARD.read_text()), "MODEL_CARD.md sha256 is stale"


def test_checkpoint_predicts_per_point_outputs():
    net = PolicyNet.load(WEIGHTS)
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(0.3, 0.6, (3000, 2)), np.zeros(3000)]
    block = np.c_[rng.uniform(0.44, 0.47, (400, 2)), rng.uniform(0.0, 0.025, 400)]
    pred = net.predict(np.vstack([table, block]))
    assert pred.sem_prob.shape == (3400, len(CLASSES)) and pred.offset_m.shape == (3400, 3)
    assert np.allclose(pred.sem_prob.sum(axis=1), 1.0, atol=1e-4)
    fg = pred.sem_prob[:, 1:].max(axis=1) > pred.sem_prob[:, 0]
    assert fg[:3000].mean() < 0.05 and fg[3000:].mean() > 0.5  # table vs block


def test_cli_eval_segmentation_prints_the_figures():
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "eval", "segmentation", "--method", "cdrgp",
                           "--camera", "realsense_d455", "--scenario", "1", "--scenes", "2", "--json"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    for key in ("AP", "AP50", "AP25", "recognition_rate", "n_scenes", "n_objects", "ms_per_scene"):
        assert key in result
    assert result["n_scenes"] == 2 and result["n_objects"] >= 8
    assert result["AP50"] >= 80.0  # clean blocks apart: the shipped model finds them
