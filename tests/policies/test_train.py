"""Training: every method learns on a tiny generated set; checkpoints carry what run time needs; resume
is exact; the CLI face refuses what it cannot do."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest
import torch

from policies.checkpoint import load_checkpoint, strip_for_inference
from policies.dataset import DemoStore
from policies.methods import TrainConfig, build_model
from policies.train import TrainingError, build_samples, evaluate_loss, train

sys.path.insert(
    0, str(Path(__file__).resolve().parent)
)  # the synthetic-demonstration helper (importlib mode)
from synthetic_demos import make_store, tiny_config

torch.set_num_threads(1)
METHODS = ["ours", "dp3", "dp_image", "bc_lstm"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_store(tmp_path_factory.mktemp("train") / "demos", n_episodes=4, n_steps=12)


@pytest.mark.parametrize("method", METHODS)
def test_each_method_learns_and_checkpoints_what_run_time_needs(
    method: str, demos: Path, tmp_path: Path
) -> None:
    # 180 small steps: enough for the epsilon-predicting methods to leave the loss plateau near 1
    config = tiny_config(
        method,
        train=TrainConfig(batch_size=8, lr=3e-3, warmup_steps=2, epochs=30, checkpoint_every_epochs=1000),
    )
    store = DemoStore.open(demos)
    samples = build_samples(store, config)
    torch.manual_seed(3)  # train() seeds the weights the same way
    before = evaluate_loss(build_model(config), samples)

    out = tmp_path / f"{method}.pt"
    result = train(method=method, demos=demos, out=out, config=config, epochs=30, seed=3)

    trained = build_model(config)
    payload = load_checkpoint(out)
    trained.load_state_dict(payload["model_state_dict"])
    after = evaluate_loss(trained, samples)
    assert after < 0.85 * before, (method, before, after)
    assert result.epochs_done == 30 and len(result.epoch_losses) == 30

    # the checkpoint: normaliser, configuration, EMA weights, data hash, every inference setting
    assert payload["method"] == method and payload["method_config"] == config.to_dict()
    assert payload["data"]["hash"] == store.data_hash() == result.data_hash
    assert set(payload["normalizers"]) == {"ee_pose", "action"}
    assert payload["inference"] == config.inference_settings()
    assert payload["preprocess"] == store.settings.preprocess.to_dict()
    ema, raw = payload["ema_state_dict"], payload["model_state_dict"]
    assert set(ema) == set(raw) and any(not torch.equal(ema[k], raw[k]) for k in ema)
    assert "optimizer" not in strip_for_inference(payload)

    with open(result.curve_csv) as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["epoch"]) for r in rows] == list(range(1, 31))
    assert result.curve_png.stat().st_size > 1000


def test_resume_continues_exactly_where_it_stopped(demos: Path, tmp_path: Path) -> None:
    config = tiny_config("ours", train=TrainConfig(batch_size=16, lr=3e-3, warmup_steps=2, epochs=4))
    straight = tmp_path / "straight.pt"
    train(method="ours", demos=demos, out=straight, config=config, epochs=4, seed=1)

    stopped = tmp_path / "stopped.pt"

    def stop_at_two(epoch: int, _loss: float) -> None:
        if epoch == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(method="ours", demos=demos, out=stopped, config=config, epochs=4, seed=1, on_epoch=stop_at_two)
    assert load_checkpoint(stopped)["train"]["epoch"] == 2
    result = train(method="ours", demos=demos, out=stopped, epochs=4, seed=1, resume=True)
    assert result.epochs_done == 4

    a, b = load_checkpoint(straight), load_checkpoint(stopped)
    for key in ("model_state_dict", "ema_state_dict"):
        for name in a[key]:
            torch.testing.assert_close(a[key][name], b[key][name], rtol=0, atol=0)
    assert [r["loss"] for r in a["train"]["epoch_rows"]] == [r["loss"] for r in b["train"]["epoch_rows"]]


def test_training_refuses_what_it_cannot_do(demos: Path, tmp_path: Path) -> None:
    with pytest.raises(TrainingError, match="no simulator signals"):  # clean demos cannot train a model
        train(method="diff_mpc", demos=demos, out=tmp_path / "x.pt")
    with pytest.raises(TrainingError, match="train 'ours'"):
        train(method="ours_no_ta", demos=demos, out=tmp_path / "x.pt")
    with pytest.raises(TrainingError, match="no checkpoint"):
        train(method="ours", demos=demos, out=tmp_path / "missing.pt", resume=True)


def test_cli_trains_and_reports_user_errors(
    demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from studyapp.cli import main

    out = tmp_path / "cli.pt"
    args = ["train", "--method", "ours", "--demos", str(demos), "--out", str(out), "--epochs", "1"]
    assert main([*args, "--num-points", "96", "--batch-size", "16"]) == 0
    saved = load_checkpoint(out)
    assert saved["method_config"]["num_points"] == 96 and saved["inference"]["num_points"] == 96
    assert saved["train"]["batch_size"] == 16 and saved["train"]["global_step"] == 3
    assert saved["train"]["device"] == "cpu"
    assert "data hash" in capsys.readouterr().out
    assert main(["train", "--method", "ours", "--demos", str(demos), "--out", str(out)]) == 2  # exists
    assert (
        main(["train", "--method", "diff_mpc", "--demos", str(demos), "--out", str(tmp_path / "d.pt")]) == 2
    )
    assert main(["train", "--method", "nope", "--demos", str(demos), "--out", str(tmp_path / "n.pt")]) == 2
    assert main(["train", "--method", "ours", "--demos", str(tmp_path), "--out", str(tmp_path / "o.pt")]) == 2
    err = capsys.readouterr().err
    assert (
        "--out" in err
        and "no simulator signals" in err
        and "unknown method" in err
        and "not a demonstration store" in err
    )
    other = ["train", "--method", "ours", "--demos", str(demos), "--out", str(tmp_path / "t.pt")]
    assert main([*other, "--init-from", str(out), "--resume"]) == 2
    assert main([*other, "--init-from", str(tmp_path / "none.pt")]) == 2
    assert main([*other, "--init-from", str(out), "--num-points", "64"]) == 2
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(out.read_bytes()[:100])
    assert main([*other, "--init-from", str(damaged)]) == 2
    assert not (tmp_path / "t.pt").exists()
    err = capsys.readouterr().err
    assert "exclude each other" in err and "no checkpoint at" in err and "comes from that checkpoint" in err
    assert f"--init-from: {damaged}" in err and "Traceback" not in err
    assert main([*other, "--init-from", str(out), "--epochs", "1"]) == 0
    assert load_checkpoint(tmp_path / "t.pt")["init_from"]["path"] == str(out.resolve())


def test_fine_tuning_starts_from_the_checkpoint_and_says_so(demos: Path, tmp_path: Path) -> None:
    config = tiny_config("ours", train=TrainConfig(batch_size=16, lr=3e-3, warmup_steps=2, epochs=8))
    base = tmp_path / "base.pt"
    train(method="ours", demos=demos, out=base, config=config, epochs=8, seed=1)
    more = make_store(tmp_path / "more", n_episodes=3, n_steps=12, seed=5)
    store = DemoStore.open(more)
    src = load_checkpoint(base)

    # two epochs (a few warm-up steps) from the trained weights stay near them; a fresh run is far away
    tuned = tmp_path / "tuned.pt"
    train(method="ours", demos=more, out=tuned, epochs=2, seed=2, init_from=base)
    fresh = tmp_path / "fresh.pt"
    train(method="ours", demos=more, out=fresh, config=config, epochs=2, seed=2)

    def distance(a: dict, key: str) -> float:
        return sum(float((a[key][k] - src[key][k]).abs().sum()) for k in src[key])

    for key in ("model_state_dict", "ema_state_dict"):
        near, far = distance(load_checkpoint(tuned), key), distance(load_checkpoint(fresh), key)
        assert near < 0.1 * far, (key, near, far)

    saved = load_checkpoint(tuned)
    assert saved["method_config"] == src["method_config"]  # the configuration comes with the weights
    assert saved["normalizers"] == src["normalizers"]  # kept, not refitted to the new data
    assert saved["data"]["hash"] == store.data_hash()
    origin = saved["init_from"]
    assert origin["path"] == str(base.resolve()) and origin["data_hash"] == src["data"]["hash"]
    assert len(origin["sha256"]) == 64 and origin["global_step"] == src["train"]["global_step"]
    assert saved["train"]["global_step"] == 2 * -(-store_samples(store, src) // 16)

    # bundling keeps the origin beside the weights (checkpoint bundle writes <method>.json)
    import hashlib
    import json

    from studyapp.cli import main

    assert (
        main(
            ["checkpoint", "bundle", str(tuned), "--to", str(tmp_path / "bundled"), "--command", "train ..."]
        )
        == 0
    )
    meta = json.loads((tmp_path / "bundled" / "ours.json").read_text())
    assert meta["init_from"] == origin and meta["training_command"] == "train ..."
    with open(tmp_path / "bundled" / "ours.pt", "rb") as f:
        assert meta["checkpoint_sha256"] == hashlib.file_digest(f, "sha256").hexdigest()

    # a fine-tune resumes like any run and keeps its origin; the two flags exclude each other
    resumed = train(method="ours", demos=more, out=tuned, epochs=3, seed=2, resume=True)
    assert resumed.epochs_done == 3 and load_checkpoint(tuned)["init_from"] == origin
    with pytest.raises(TrainingError, match="exclude"):
        train(method="ours", demos=more, out=tuned, epochs=4, resume=True, init_from=base)
    # a bundled checkpoint (stripped: EMA weights only) can be fine-tuned too; the model starts from the EMA
    from policies.checkpoint import save_checkpoint

    stripped = tmp_path / "bundled.pt"
    save_checkpoint(stripped, strip_for_inference(src))
    again = tmp_path / "again.pt"
    train(method="ours", demos=more, out=again, epochs=1, seed=2, init_from=stripped)
    assert distance(load_checkpoint(again), "ema_state_dict") < 0.1 * distance(
        load_checkpoint(fresh), "ema_state_dict"
    )
    with pytest.raises(TrainingError, match="not 'dp3'"):
        train(method="dp3", demos=more, out=tmp_path / "d.pt", epochs=1, init_from=base)
    with pytest.raises(TrainingError, match="no checkpoint"):
        train(method="ours", demos=more, out=tmp_path / "x.pt", epochs=1, init_from=tmp_path / "none.pt")


def store_samples(store: DemoStore, payload: dict) -> int:
    from policies.methods import MethodConfig

    return len(build_samples(store, MethodConfig.from_dict(payload["method_config"])))
