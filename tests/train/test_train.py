"""Training: a smoke run per config, convergence, resume, DDP over 2 CPU processes, kill and resume."""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from polenet.cli.main import main  # noqa: E402

from toydata import make_toy_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CONFIGS = sorted((REPO / "configs").glob("*.yaml"))
QUIET = ["--trainer.enable_progress_bar", "false"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return make_toy_dataset(tmp_path_factory.mktemp("toy"), n_pairs=8)


def _metrics(run: Path) -> list[dict]:
    rows = []
    for f in sorted((run / "logs").glob("version_*/metrics.csv")):
        with open(f) as fh:
            rows += list(csv.DictReader(fh))
    return rows


def _ckpt(path: Path) -> dict:
    return torch.load(path, weights_only=True)


@pytest.mark.parametrize("config", CONFIGS, ids=[c.stem for c in CONFIGS])
def test_fast_dev_run_each_config(toy, tmp_path, config):
    # pre-training shortened (the stereo configs pre-train the PixelNet for 300-1500 steps); it still
    # runs, with each config's schedule
    short = ["--model.pretrain_steps", "20"] if "pretrain_steps" in config.read_text() else []
    rc = main(["train", "--data", str(toy), "--config", str(config), "--out", str(tmp_path / "run"),
               "--trainer.fast_dev_run", "true", *short, *QUIET])
    assert rc == 0


def test_joint_fit_converges_and_learns_bounds(toy, tmp_path):
    run = tmp_path / "run"
    rc = main(["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"), "--out", str(run),
               "--trainer.max_epochs", "10", *QUIET])
    assert rc == 0
    f1 = [float(r["val/segment_f1"]) for r in _metrics(run) if r.get("val/segment_f1")]
    assert f1[-1] >= 0.9, f1
    ck = _ckpt(run / "checkpoints" / "last.ckpt")
    start = ck["polenet"]["net_config"]["colour"]
    # the grey pole sits among a saturated sky: the joint fit must tighten the saturation bound
    assert start["sat_high"] < 0.95
    assert ck["polenet"]["data_hash"]


def test_resume_continues_from_last_checkpoint(toy, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--data", str(toy), "--config", str(REPO / "configs/hand-tuned.yaml"), "--out", str(run), *QUIET]
    assert main(args + ["--trainer.max_epochs", "1"]) == 0
    first = _ckpt(run / "checkpoints" / "last.ckpt")
    assert main(args + ["--trainer.max_epochs", "2"]) == 0
    second = _ckpt(run / "checkpoints" / "last.ckpt")
    assert second["epoch"] == first["epoch"] + 1
    assert second["global_step"] > first["global_step"]


def test_bad_dataset_is_one_line_error(tmp_path, capsys):
    rc = main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0] and "does not exist" in err[0]


def _polenet() -> list[str]:
    return [sys.executable, "-m", "polenet.cli.main"]


def test_ddp_two_cpu_processes_gloo(toy, tmp_path):
    run = tmp_path / "run"
    cmd = _polenet() + ["-v", "train", "--data", str(toy), "--config", str(REPO / "configs/hand-tuned.yaml"),
                        "--out", str(run), "--trainer.strategy", "ddp", "--trainer.devices", "2",
                        "--trainer.max_epochs", "1", *QUIET]
    env = {**os.environ, "PL_DISABLE_FORK": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = proc.stderr + proc.stdout
    assert "distributed_backend=gloo" in log and "Starting with 2 processes" in log, log[-2000:]
    ck = _ckpt(run / "checkpoints" / "last.ckpt")
    assert ck["global_step"] >= 1


def test_sigkill_leaves_a_loadable_checkpoint_and_resumes(toy, tmp_path):
    run = tmp_path / "run"
    cmd = _polenet() + ["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"),
                        "--out", str(run), "--trainer.max_epochs", "200", *QUIET]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    last = run / "checkpoints" / "last.ckpt"
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not last.exists():
            time.sleep(0.2)
        assert last.exists(), "no checkpoint written within 120 s"
        time.sleep(1.5)  # let it overwrite last.ckpt a few times, then kill it mid-run
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed = _ckpt(last)  # loads: never a half-written file
    leftovers = [p.name for p in (run / "checkpoints").iterdir() if ".tmp" in p.name]
    assert all(p.startswith(".") for p in leftovers)  # at most a hidden temporary, never a broken last.ckpt
    rc = main(["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"), "--out", str(run),
               "--trainer.max_epochs", str(killed["epoch"] + 2), *QUIET])
    assert rc == 0
    assert _ckpt(last)["global_step"] > killed["global_step"]


def test_cosine_schedule_decays_the_learning_rate(toy, tmp_path):
    run = tmp_path / "run"
    rc = main(["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"), "--out", str(run),
               "--trainer.max_epochs", "2", "--model.lr_schedule", "cosine", *QUIET])
    assert rc == 0
    ck = _ckpt(run / "checkpoints" / "last.ckpt")
    (sched,) = ck["lr_schedulers"]
    # at the end of the run both groups sit at 5 % of their base rates
    assert sched["_last_lr"] == pytest.approx([0.05 * b for b in sched["base_lrs"]], rel=1e-3)


def test_init_weights_starts_the_fit_from_a_checkpoint(toy, tmp_path):
    base = tmp_path / "base"
    args = ["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"), *QUIET]
    assert main(args + ["--out", str(base), "--trainer.max_epochs", "1"]) == 0
    start = _ckpt(base / "checkpoints" / "last.ckpt")["state_dict"]
    # nothing learns (both rates 0) and nothing is re-initialised: the weights are the checkpoint's
    tuned = tmp_path / "tuned"
    assert main(args + ["--out", str(tuned), "--trainer.max_epochs", "1", "--model.lr", "0", "--model.lr_bounds", "0",
                        "--model.init_weights", str(base / "checkpoints" / "last.ckpt"),
                        "--data.augment", "{}"]) == 0
    end = _ckpt(tuned / "checkpoints" / "last.ckpt")["state_dict"]
    assert start.keys() == end.keys()
    for k in start:
        if k != "net.decision_threshold":  # calibrated on validation at the end of each fit
            assert torch.equal(start[k], end[k]), k
    # a fresh fit of the same config does not start there (the test can fail)
    fresh = tmp_path / "fresh"
    assert main(args + ["--out", str(fresh), "--trainer.max_epochs", "1", "--model.lr", "0", "--model.lr_bounds", "0"]) == 0
    other = _ckpt(fresh / "checkpoints" / "last.ckpt")["state_dict"]
    assert any(not torch.equal(start[k], other[k]) for k in start if k != "net.decision_threshold")


def test_init_weights_may_run_the_same_network_differently(toy, tmp_path):
    """Fine-tuning for another image size: the same weights with another minimum segment area (how
    the network runs, not what it is) start from the checkpoint; the run's config keeps its own."""
    base = tmp_path / "base"
    args = ["train", "--data", str(toy), *QUIET, "--trainer.max_epochs", "1"]
    assert main(args + ["--config", str(REPO / "configs/joint.yaml"), "--out", str(base)]) == 0
    cfg = tmp_path / "small.yaml"
    text = (REPO / "configs/joint.yaml").read_text()
    assert "steps: 2}\n" in text
    cfg.write_text(text.replace("steps: 2}\n", "steps: 2}\n        segments: {top_k: 16, min_area: 12}\n", 1))
    tuned = tmp_path / "tuned"
    assert main(args + ["--config", str(cfg), "--out", str(tuned), "--model.lr", "0", "--model.lr_bounds", "0",
                        "--model.init_weights", str(base / "checkpoints" / "last.ckpt")]) == 0
    start = _ckpt(base / "checkpoints" / "last.ckpt")
    end = _ckpt(tuned / "checkpoints" / "last.ckpt")
    for k in start["state_dict"]:
        if k != "net.decision_threshold":
            assert torch.equal(start["state_dict"][k], end["state_dict"][k]), k
    assert start["polenet"]["net_config"]["segments"]["min_area"] == 50
    assert end["polenet"]["net_config"]["segments"]["min_area"] == 12


def test_init_weights_of_another_network_is_one_line_error(toy, tmp_path, capsys):
    base = tmp_path / "base"
    assert main(["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"), "--out", str(base),
                 "--trainer.max_epochs", "1", *QUIET]) == 0
    stereo = REPO / "configs/stereo-aug.yaml"  # a PixelNet front end: not joint.yaml's network
    rc = main(["train", "--data", str(toy), "--config", str(stereo), "--out", str(tmp_path / "t"),
               "--trainer.max_epochs", "1", "--model.init_weights", str(base / "checkpoints" / "last.ckpt"), *QUIET])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) >= 1 and "last.ckpt" in err[-1] and "fine-tuning needs the same net" in err[-1]


def test_several_datasets_are_pooled_with_their_own_sources(toy, tmp_path):
    import os

    from polenet.data.dataset import load_dataset
    from polenet.train.datamodule import PoleDataModule, pooled_dataset

    other = make_toy_dataset(tmp_path / "other", n_pairs=4)
    one, two = load_dataset(toy), load_dataset(other)
    pooled = pooled_dataset([str(toy), str(other)])
    assert len(pooled) == len(one) + len(two)
    # the two sets' scene_0001 stay two sources
    assert len(set(pooled.sources)) == len(set(one.sources)) + len(set(two.sources))
    dm = PoleDataModule(data=os.pathsep.join([str(toy), str(other)]), max_side=None, crop_width=None)
    dm.setup()
    assert len(dm.train_set) + len(dm.val_set) == 2 * (len(one) + len(two))  # both images of each pair
    rc = main(["train", "--data", str(toy), "--data", str(other), "--config", str(REPO / "configs/joint.yaml"),
               "--out", str(tmp_path / "run"), "--trainer.fast_dev_run", "true", *QUIET])
    assert rc == 0
