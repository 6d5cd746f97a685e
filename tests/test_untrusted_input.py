"""Files a user receives are input, not code: a crafted checkpoint is refused before anything
of it runs, by every command that reads one; mtlfw's own checkpoints load as before."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_app


class _RunsACommand:
    """What a crafted checkpoint hides: unpickling it calls ``os.system`` (here a harmless touch)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _crafted(src: Path, dst: Path, marker: Path) -> Path:
    """A copy of the real checkpoint ``src`` with a code-running object beside its weights."""
    ck = torch.load(src, map_location="cpu", weights_only=True)
    ck["callbacks"]["x"] = _RunsACommand(marker)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, dst)
    return dst


@pytest.fixture
def crafted_run(tiny_run, tmp_path):
    """A copy of the shared training run whose best.ckpt and last.ckpt are crafted."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    marker = tmp_path / "PWNED"
    for name in ("best.ckpt", "last.ckpt"):
        _crafted(tiny_run / "checkpoints" / name, run / "checkpoints" / name, marker)
    return run, marker


@pytest.mark.slow
@pytest.mark.parametrize("command", ["evaluate", "predict", "train-resume"])
def test_a_crafted_checkpoint_is_refused_by_every_command_before_it_runs(crafted_run, command, tmp_path, cache_dir):
    run, marker = crafted_run
    ckpt = run / "checkpoints" / ("last.ckpt" if command == "train-resume" else "best.ckpt")
    if command == "train-resume":
        res = run_app(["+task=[fg,gh]", "data.train_frames=2", "data.val_frames=1", "data.beams=32",
                       "data.voxel_size=[0.4,0.4,0.4]", "trainer.max_epochs=2", "trainer.enable_progress_bar=false",
                       "logger.name=none", f"data.cache_dir={cache_dir}", f"hydra.run.dir={run}", "resume=last"], ok=False)
    else:
        res = run_app([f"ckpt={ckpt}", f"hydra.run.dir={tmp_path / 'out'}", f"out_dir={tmp_path / 'out'}"],
                      module=f"mtlfw.{command}", ok=False)
    assert res.returncode != 0
    assert not marker.exists(), "the checkpoint's code ran"
    err = res.stderr
    assert f"{ckpt} refused: its pickle names posix.system" in err, err[-3000:]
    assert "allow_checkpoint_globals" in err and "Traceback" not in err


@pytest.mark.slow
def test_no_setting_reads_a_crafted_checkpoint_with_plain_pickle(crafted_run, tmp_path):
    """The opt-in that once read a file with plain pickle is gone: the setting is unknown, and
    adding it by force changes nothing."""
    run, marker = crafted_run
    ckpt = run / "checkpoints" / "best.ckpt"
    common = [f"ckpt={ckpt}", f"out_dir={tmp_path / 'out'}", f"hydra.run.dir={tmp_path / 'out'}"]
    unknown = run_app([*common, "trust_checkpoint=true"], module="mtlfw.evaluate", ok=False)
    assert unknown.returncode != 0 and "trust_checkpoint" in unknown.stderr, unknown.stderr[-2000:]
    forced = run_app([*common, "+trust_checkpoint=true"], module="mtlfw.evaluate", ok=False)
    assert forced.returncode != 0 and f"{ckpt} refused: its pickle names posix.system" in forced.stderr
    assert not marker.exists(), "the checkpoint's code ran"


@pytest.mark.slow
def test_the_study_pool_and_the_library_refuse_a_crafted_checkpoint(crafted_run):
    """What the studies' job pool reads (evaluate_run), and the library's reader: the offending
    global by name, nothing run."""
    from mtlfw.apps.evaluate import evaluate_run
    from mtlfw.checkpoint import UnsafeCheckpointError, read_checkpoint

    run, marker = crafted_run
    ckpt = run / "checkpoints" / "best.ckpt"
    with pytest.raises(UnsafeCheckpointError, match=f"{ckpt} refused: its pickle names posix.system"):
        evaluate_run(ckpt, "val")
    with pytest.raises(UnsafeCheckpointError):
        read_checkpoint(ckpt)
    assert not marker.exists()


@pytest.mark.slow
def test_own_checkpoints_load_with_numpy_values_and_plugin_allowed_types(tiny_run, tmp_path):
    """A checkpoint of mtlfw's own loads as data; numpy arrays and scalars (as a plugin's
    ``on_save_checkpoint`` may store) are allowed; a plugin's own type only once it allows it."""
    from mtlfw.apps.common import load_module
    from mtlfw.checkpoint import (
        _EXTRA_GLOBALS,
        UnsafeCheckpointError,
        allow_checkpoint_globals,
        read_checkpoint,
    )

    ck = read_checkpoint(tiny_run / "checkpoints" / "best.ckpt")
    module = load_module(tiny_run / "checkpoints" / "best.ckpt")
    assert set(module.model.heads) == {"fg", "gh"}
    ck["extra"] = {"array": np.arange(4, dtype=np.float32), "scalar": np.float64(2.5), "int": np.int64(3)}
    path = tmp_path / "numpy.ckpt"
    torch.save(ck, path)
    back = read_checkpoint(path)["extra"]
    assert back["array"].tolist() == [0, 1, 2, 3] and back["scalar"] == 2.5 and back["int"] == 3

    ck["extra"] = Path("/a/b")
    torch.save(ck, path)
    with pytest.raises(UnsafeCheckpointError, match="pathlib.PosixPath"):
        read_checkpoint(path)
    n = len(_EXTRA_GLOBALS)
    try:
        allow_checkpoint_globals(type(Path("/a")))
        assert read_checkpoint(path)["extra"] == Path("/a/b")
    finally:
        del _EXTRA_GLOBALS[n:]


@pytest.mark.slow
def test_a_state_dict_without_hyper_parameters_is_not_an_mtlfw_checkpoint(tiny_run, tmp_path):
    ck = torch.load(tiny_run / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)
    path = tmp_path / "bare.ckpt"
    torch.save({"state_dict": ck["state_dict"]}, path)
    res = run_app([f"ckpt={path}", f"hydra.run.dir={tmp_path / 'out'}"], module="mtlfw.evaluate", ok=False)
    assert res.returncode != 0
    assert f"evaluate: {path} is not an mtlfw checkpoint: it has a state_dict but no hyper_parameters" in res.stderr
    assert "KeyError" not in res.stderr
