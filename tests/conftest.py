import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
AV2_ROOT = Path(os.environ.get("MTLFW_AV2_ROOT", REPO.parent / "shared" / "data" / "av2"))
AV2_LOG = AV2_ROOT / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
FRONT_RANGE = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)


@pytest.fixture(scope="session")
def av2_log() -> Path:
    if not AV2_LOG.is_dir():
        pytest.skip(f"Argoverse 2 log not found at {AV2_LOG}")
    return AV2_LOG


@pytest.fixture(scope="session")
def av2_sweeps(av2_log):
    from mtlfw.data.av2 import read_lidar_sweep

    files = sorted((av2_log / "sensors" / "lidar").glob("*.feather"))
    return [torch.from_numpy(read_lidar_sweep(f)) for f in files]


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


PLUGIN_DIR = REPO / "examples" / "mtlfw_example_plugin"
HELPERS_DIR = REPO / "tests" / "helpers"


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> str:
    """One synthetic-frame cache for every test that runs the apps (frames are keyed by content)."""
    return str(tmp_path_factory.mktemp("mtlfw_cache"))


def app_env(pythonpath=()) -> dict:
    """The environment of an app subprocess: full Hydra errors, the example plugin and the test
    callbacks importable."""
    import os

    env = dict(os.environ, HYDRA_FULL_ERROR="1")
    env["PYTHONPATH"] = os.pathsep.join([str(PLUGIN_DIR), str(HELPERS_DIR), *map(str, pythonpath),
                                         env.get("PYTHONPATH", "")])
    return env


def run_app(args, module="mtlfw.train", ok=True, timeout=600, pythonpath=()):
    """Run ``python -m <module> <args>`` from the repository root; with ``ok``, assert it succeeded."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=app_env(pythonpath), capture_output=True,
                         text=True, timeout=timeout, check=False)
    if ok:
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-5000:]
    return res


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, cache_dir) -> Path:
    """One real training run (FG + GH, one epoch of two small frames) through the CLI, shared by
    the tests that need a checkpoint of mtlfw's own; copy it before changing anything in it."""
    out = tmp_path_factory.mktemp("tiny_run") / "run"
    run_app(["+task=[fg,gh]", "data.train_frames=2", "data.val_frames=1", "data.beams=32",
             "data.voxel_size=[0.4,0.4,0.4]", "trainer.max_epochs=1", "trainer.enable_progress_bar=false",
             "logger.name=none", f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"])
    return out
