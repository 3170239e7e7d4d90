"""Every command a user types gets at least one test through `studyapp.cli.main`: its exit code and what it
prints, checked against the store, the protocol files, the checkpoint or the demonstration store it reports on.
(`run` and `bench loop` are tested in tests/studyapp/runner/test_run_cli.py.)"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from studyapp.cli import main

ROOT = Path(__file__).resolve().parents[2]
STATIC_PROTOCOL = ROOT / "protocols" / "examples" / "sim_static_eval.toml"
OURS = ROOT / "policies" / "checkpoints" / "ours.pt"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# ---------------------------------------------------------------------------------------------- protocols


def test_protocol_list_names_every_builtin_with_its_title_and_hash(capsys) -> None:
    from protocols.schema import builtin_names, load_protocol

    code, out, _ = run(capsys, "protocol", "list")
    assert code == 0
    lines = out.strip().splitlines()
    assert builtin_names() == ["canonical_motion", "capability", "sim_benchmark"]
    assert len(lines) == 3
    for line, name in zip(lines, builtin_names(), strict=True):
        proto = load_protocol(name)
        assert line.split()[0] == name
        assert proto.spec.title in line and f"(sha256 {proto.sha256[:12]})" in line


@pytest.mark.parametrize("which", ["capability", str(STATIC_PROTOCOL)])
def test_protocol_show_prints_the_exact_text_and_its_hash(capsys, which: str) -> None:
    code, out, _ = run(capsys, "protocol", "show", which)
    assert code == 0
    header, _, text = out.partition("\n")
    sha = re.fullmatch(r"# (.+)  sha256 ([0-9a-f]{64})", header)
    assert sha is not None, header
    text = text.removesuffix("\n")  # print() adds one
    assert hashlib.sha256(text.encode("utf-8")).hexdigest() == sha.group(2)  # the hash is of what is shown
    expected = Path(which) if which.endswith(".toml") else ROOT / "protocols" / "builtin" / f"{which}.toml"
    assert text == expected.read_text(encoding="utf-8")
    assert tomllib.loads(text)["name"] == expected.stem


def test_protocol_show_of_an_unknown_name_exits_2(capsys) -> None:
    code, out, err = run(capsys, "protocol", "show", "no_such_protocol")
    assert code == 2 and out == "" and "no_such_protocol" in err


# ---------------------------------------------------------------------------------------------- a study


@pytest.fixture
def study_dir(tmp_path: Path, capsys) -> Path:
    d = tmp_path / "s"
    assert run(capsys, "init", "--study", str(d), "--protocol", "canonical_motion", "--seed", "3")[0] == 0
    return d


def test_status_of_a_new_study_shows_its_protocol_and_pending_trials(study_dir: Path, capsys) -> None:
    from protocols.schema import load_protocol

    code, out, _ = run(capsys, "status", "--study", str(study_dir))
    assert code == 0
    sha = load_protocol("canonical_motion").sha256
    assert out.startswith(f"s: protocol canonical_motion ({sha[:12]})")
    assert "trials 252: pending 252" in out
    assert "attempts 0" in out and "PROTOCOL CHANGED" not in out
    code, out, _ = run(capsys, "status", "--study", str(study_dir), "--json")
    st = json.loads(out)
    assert code == 0 and st["trials"] == 252 and st["trials_by_status"] == {"pending": 252}
    assert st["protocol_sha256"] == sha and st["attempts"] == 0 and st["participants"] == []


def test_participant_list_shows_who_is_enrolled(study_dir: Path, capsys) -> None:
    code, out, _ = run(capsys, "participant", "list", "--study", str(study_dir))
    assert code == 0 and out.strip() == "no participants enrolled yet"
    for sex, height, arm in (("f", "168", "71"), ("m", "182.5", "80")):
        args = ("--sex", sex, "--height-cm", height, "--arm-length-cm", arm)
        assert run(capsys, "participant", "add", "--study", str(study_dir), *args)[0] == 0
    assert run(capsys, "participant", "withdraw", "--study", str(study_dir), "P02", "--reason", "ill")[0] == 0
    code, out, _ = run(capsys, "participant", "list", "--study", str(study_dir))
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[0].split() == ["id", "slot", "sex", "height_cm", "arm_cm", "trials", "status"]
    rows = {line.split()[0]: line.split() for line in lines if re.match(r"P\d\d ", line)}
    assert rows["P01"][:6] == ["P01", "1", "f", "168", "71", "0/28"] and len(rows["P01"]) == 6
    assert rows["P02"][:6] == ["P02", "2", "m", "182.5", "80", "0/28"]
    assert "withdrawn: ill" in out
    code, out, _ = run(capsys, "participant", "list", "--study", str(study_dir), "--json")
    people = json.loads(out)
    assert code == 0 and [p["pseudonym"] for p in people] == ["P01", "P02"]
    assert [p["withdrawn"] for p in people] == [False, True] and people[0]["arm_length_cm"] == 71


# ---------------------------------------------------------------------------------------------- dry-run


@pytest.fixture(scope="module")
def dry_run_study(tmp_path_factory) -> tuple[Path, int, str]:
    """A static-arm study with one DP3 trial dry-run through the CLI (~20-45 s on 2 cores): (folder, exit
    code, what it printed)."""
    d = tmp_path_factory.mktemp("dry") / "s"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):  # capsys is per test; this runs once for the module
        assert main(["init", "--study", str(d), "--protocol", str(STATIC_PROTOCOL), "--seed", "1"]) == 0
        buf.truncate(0)
        code = main(["dryrun", "--study", str(d), "--limit", "1", "--method", "dp3", "--tier", "fast"])
    return d, code, buf.getvalue()


def test_dryrun_runs_the_trials_it_is_asked_for_and_summarises_them(dry_run_study, capsys) -> None:
    d, code, out = dry_run_study
    assert code == 0
    assert re.search(r"^1 trials run in [\d.]+ s", out, re.M), out
    ends = re.search(r"ends: (\w+) 1$", out, re.M)
    assert ends is not None, out
    ratio = re.search(r"mean dressing ratio ([\d.]+) over 1 committed trials", out)
    assert ratio is not None, out
    # what it printed is what the store holds: one DP3 trial done, by a virtual participant, nothing else
    code, st_out, _ = run(capsys, "status", "--study", str(d), "--json")
    st = json.loads(st_out)
    assert code == 0 and st["trials_by_status"] == {"completed": 1, "pending": 83}
    assert st["termination_reasons"] == {ends.group(1): 1}
    code, sched, _ = run(capsys, "schedule", "--study", str(d), "--json")
    done = [r for r in json.loads(sched) if r["status"] == "completed"]
    assert [r["method"] for r in done] == ["dp3"]
    from studyapp.store.models import Attempt
    from studyapp.study.folders import open_study

    with open_study(d) as study, study.read() as s:
        attempts = s.query(Attempt).all()
        assert len(attempts) == 1 and attempts[0].simulated and attempts[0].tier == "fast"
        assert attempts[0].dressing_ratio == pytest.approx(float(ratio.group(1)), abs=5e-4)


def test_status_after_a_dry_run_shows_the_attempt_and_the_virtual_participants(dry_run_study, capsys) -> None:
    d, _, _ = dry_run_study
    code, out, _ = run(capsys, "status", "--study", str(d))
    assert code == 0
    assert "trials 84: completed 1, pending 83" in out
    assert re.search(r"attempts 1: \w+ 1", out) and "recordings: 1/1 sealed ones match their checksums" in out
    assert re.search(r"ends: \w+ 1", out)
    # the dry-run enrolled one virtual participant per slot (4 body models)
    rows = [line.split() for line in out.splitlines() if re.match(r"P0\d ", line)]
    assert [r[0] for r in rows] == ["P01", "P02", "P03", "P04"]
    assert all(r[2] == "yes" for r in rows)  # the "virtual" column
    code, out, _ = run(capsys, "participant", "list", "--study", str(d))
    assert code == 0 and out.count("virtual") == 4


# ---------------------------------------------------------------------------------------------- demo


def test_demo_opens_the_default_study_and_walks_the_session_flow(tmp_path: Path, capsys, monkeypatch) -> None:
    # --trials 0: the flow without running a trial (the runner is tested through dryrun and run)
    monkeypatch.setenv("STUDYAPP_DATA_DIR", str(tmp_path / "data"))
    code, out, _ = run(capsys, "walkthrough", "--trials", "0")
    assert code == 0
    where = tmp_path / "data" / "default-study"
    assert f"created the default study {where}" in out
    assert "enrolled virtual participant P01" in out and "enrolled rehearsal participant P02" in out
    assert re.search(r"schedule: 252 trials in 9 slots; P01 has 28:", out)
    # 2 garments x 2 motions: four blocks, each running the seven methods under blinded letters
    blocks = re.findall(r"^  block (\d+): .* methods \(blinded\) ((?:[A-G] ?){7})$", out, re.M)
    assert [b for b, _ in blocks] == ["1", "2", "3", "4"]
    assert all(sorted(codes.split()) == list("ABCDEFG") for _, codes in blocks)
    assert "progress: 0/252 trials completed" in out
    export = where / "reports" / "trials.csv"
    assert f"exported the tidy trial table to {export}" in out
    with export.open(newline="") as f:
        assert len(list(csv.DictReader(f))) == 252
    # a second time it opens the same study and enrols nobody new
    code, out, _ = run(capsys, "walkthrough", "--trials", "0")
    assert code == 0 and f"opened the study {where}" in out and "enrolled" not in out
    code, out, _ = run(capsys, "participant", "list", "--study", str(where), "--json")
    assert [(p["pseudonym"], p["simulated"], p["rehearsal"]) for p in json.loads(out)] == [
        ("P01", True, False),
        ("P02", True, True),
    ]


# ---------------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_info_describes_the_bundled_checkpoint(capsys) -> None:
    code, out, _ = run(capsys, "checkpoint", "info", str(OURS))
    assert code == 0
    info = json.loads(out)
    bundled = json.loads(OURS.with_suffix(".json").read_text())  # written beside it by `checkpoint bundle`
    assert info["method"] == "ours"
    assert info["data"]["hash"] == bundled["data"]["hash"]
    assert info["inference"] == bundled["inference"]
    assert info["train"]["global_step"] == bundled["global_step"]
    assert "losses" not in info["train"]  # the per-step history is left out


def test_checkpoint_info_of_something_else_exits_2(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    code, out, err = run(capsys, "checkpoint", "info", str(bad))
    assert code == 2 and out == "" and str(bad) in err


# ---------------------------------------------------------------------------------------------- demos


def _demo_store(path: Path) -> str:
    """Three one-step episodes (two garments); returns the store's data hash."""
    from policies.dataset import DemoStore, EpisodeInfo, StoreSettings
    from policies.preprocess import PreprocessConfig

    settings = StoreSettings(
        preprocess=PreprocessConfig(crop_min_m=(-1.0, -1.0, -1.0), crop_max_m=(1.0, 1.0, 1.0), num_points=16),
        T_base_camera=np.eye(4),
    )
    rng = np.random.default_rng(0)
    store = DemoStore.create(path, settings)
    with store:
        for garment, body in (("vest", "male_slim"), ("shirt", "female_heavy"), ("vest", "male_slim")):
            info = EpisodeInfo(
                garment=garment, body_model=body, arm_config={}, source="sim", operator="scripted"
            )
            writer = store.begin_episode(info)
            writer.add_step(
                points_base=rng.uniform(-0.5, 0.5, (64, 3)),
                T_base_tcp=np.eye(4),
                T_base_target=np.eye(4),
                t_s=0.0,
            )
            writer.end({"dressing_ratio": 1.0, "insertion_success": True})
        return store.data_hash()


def test_demos_info_counts_episodes_and_prints_the_data_hash(tmp_path: Path, capsys) -> None:
    path = tmp_path / "demos"
    data_hash = _demo_store(path)
    code, out, _ = run(capsys, "demos", "info", str(path))
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[0] == f"{path}: 3 episodes, data hash {data_hash}"
    assert [line.split() for line in lines[1:]] == [
        ["shirt", "female_heavy", "1"],
        ["vest", "male_slim", "2"],
    ]
    code, out, err = run(capsys, "demos", "info", str(tmp_path / "nothing"))
    assert code == 2 and out == "" and "not a readable demonstration store" in err


@pytest.mark.parametrize("content", [b"garbage" * 300, b"", b"PK\x03\x04 truncated zip"])
def test_train_init_from_a_damaged_checkpoint_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys, content: bytes
) -> None:
    demos, bad, out = tmp_path / "demos", tmp_path / "bad.pt", tmp_path / "out.pt"
    _demo_store(demos)
    bad.write_bytes(content)
    argv = ["train", "--method", "dp3", "--demos", demos, "--out", out, "--init-from", bad]
    code, _, err = run(capsys, *map(str, argv))
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert f"--init-from: {bad} is damaged, truncated or not a studyapp.policy/1 checkpoint" in err
    assert "weights_only" not in err and not out.exists()
