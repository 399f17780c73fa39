"""facebank.batch and ``facebank batch``: an archive through several characters on Dask, resumable.

Two demo-sized characters (the demo bank, once with its own file's options and once with an L1 prior),
short demo takes; every cluster is bound to 127.0.0.1. One LocalCluster of 2 workers serves most runs
(``scheduler=`` its address); the CLI starts its own; a real ``dask scheduler`` + ``dask worker`` pair is
started as subprocesses for the worker-death and interrupted-run tests.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from facebank import batch  # noqa: E402
from facebank.errors import FacebankError  # noqa: E402

DASK = Path(sys.executable).with_name("dask")


# ------------------------------------------------------------------------------------------------ fixtures

@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Two character files on one demo bank, five short takes (one CSV), a corrupt take and a take of
    another performer's markers, in a folder."""
    from facebank.cli.cmd_demo import DEMO_CHARACTER
    from facebank.demo import demo_bank, demo_map, demo_script, demo_take
    from facebank.formats.csvtake import write_csv_take
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc

    root = tmp_path_factory.mktemp("batch")
    bank = demo_bank()
    mmap = demo_map(bank)
    chars = root / "chars"
    (chars / "bank").mkdir(parents=True)
    write_obj(chars / "bank" / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, name in enumerate(bank.names):
        write_obj(chars / "bank" / f"{name}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    write_map(chars / "map.toml", mmap)
    (chars / "demo.toml").write_text(DEMO_CHARACTER)
    (chars / "sparse.toml").write_text(DEMO_CHARACTER.replace('name = "demo"', 'name = "sparse"')
                                       + "\n[solve]\nl1 = 0.01\nsmoothness = 0.5\n")
    takes = root / "takes"
    takes.mkdir()
    for seed in range(5):
        frames = 90 + 30 * seed
        take = demo_take(bank, mmap, demo_script(bank.names, frames, 60.0, seed), seed=seed, noise_mm=0.3,
                         occlusion=0.01)
        if seed == 4:
            write_csv_take(takes / f"take{seed}.csv", take)
        else:
            write_trc(takes / f"take{seed}.trc", take)
    good = sorted(p.name for p in takes.iterdir())
    (takes / "broken.trc").write_text("PathFileType\t4\t(X/Y/Z)\tbroken.trc\nthis is not a TRC file\n")
    other = demo_take(bank, mmap, demo_script(bank.names, 60, 60.0, 9), seed=9)
    from dataclasses import replace

    write_trc(takes / "stranger.trc", replace(other, names=tuple(f"X{n}" for n in other.names)))
    return {"root": root, "takes": takes, "chars": [chars / "demo.toml", chars / "sparse.toml"],
            "good": good, "bank": bank}


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 worker processes, one thread each, on 127.0.0.1."""
    import logging

    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                     silence_logs=logging.ERROR)
    yield c
    c.close()


@pytest.fixture(scope="module")
def reference(archive, cluster, tmp_path_factory):
    """A clean run of the whole folder on the LocalCluster of 2 workers."""
    out = tmp_path_factory.mktemp("ref") / "out"
    seen = []
    res = batch.run([archive["takes"]], archive["chars"], out, scheduler=cluster.scheduler_address,
                    on_result=seen.append)
    return {"out": out, "result": res, "seen": seen}


def outputs(out: Path) -> dict[str, bytes]:
    """Every task output under OUT/<character>/<take>/ except task.json (timings, worker)."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.glob("*/*/**/*"))
            if p.is_file() and p.name != batch.TASK_FILE}


def start_dask(tmp: Path, n_workers: int):
    """`dask scheduler` and `n_workers` nanny-less `dask worker`s as subprocesses on 127.0.0.1."""
    sched_file = tmp / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env)]
    deadline = time.monotonic() + 30
    while not sched_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    address = json.loads(sched_file.read_text())["address"]
    for _ in range(n_workers):
        procs.append(subprocess.Popen([str(DASK), "worker", address, "--nthreads", "1", "--no-nanny",
                                       "--host", "127.0.0.1", "--no-dashboard", "--death-timeout", "30"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
    from distributed import Client

    with Client(address, timeout=30) as client:
        client.wait_for_workers(n_workers, timeout=60)
    return address, procs


def stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


# ------------------------------------------------------------------------------------------------ runs

def test_local_cluster_runs_every_pair_and_matches_facebank_solve(archive, reference, tmp_path):
    res, out = reference["result"], reference["out"]
    good = [Path(n).stem for n in archive["good"]]
    assert res.workers == 2
    assert sorted(r.key for r in res.records) == sorted(f"{c}/{t}" for c in ("demo", "sparse")
                                                       for t in good + ["broken", "stranger"])
    done = [r for r in res.records if r.status == "done"]
    assert sorted(r.key for r in done) == sorted(f"{c}/{t}" for c in ("demo", "sparse") for t in good)
    assert all(r.ran for r in res.records)
    assert len({r.data["worker"] for r in done}) == 2  # both worker processes took tasks
    assert len(reference["seen"]) == len(res.records)
    # each task is what `facebank solve CHARACTER TAKE` writes, byte for byte
    from facebank.cli import main

    for char, take in (("demo", "take1.trc"), ("sparse", "take4.csv")):
        solo = tmp_path / f"{char}-solo"
        path = archive["chars"][0 if char == "demo" else 1]
        assert main(["solve", str(path), str(archive["takes"] / take), "-o", str(solo)]) == 0
        folder = out / char / Path(take).stem
        for name in ("weights.csv", "confidence.csv"):
            assert (folder / name).read_bytes() == (solo / name).read_bytes(), (char, take, name)
    # the two characters solved differently (the L1 prior), so the outputs are not one file twice
    assert (out / "demo" / "take1" / "weights.csv").read_bytes() != (out / "sparse" / "take1" / "weights.csv").read_bytes()
    # frames and residuals in the records are the takes' own
    rec = {r.key: r for r in res.records}
    assert rec["demo/take2"].frames == 150 and rec["sparse/take0"].frames == 90
    assert 0.05 < rec["demo/take2"].residual_rms < 5.0  # mm: the takes carry 0.3 mm tracker noise


def test_a_corrupt_take_fails_alone_and_an_uncovered_one_is_left_out(archive, reference):
    """A damaged take fails with its error; a take of other markers (another performer's) is no failure:
    the pair is left out, said in one line of the summary."""
    res, out = reference["result"], reference["out"]
    rec = {r.key: r for r in res.records}
    for char in ("demo", "sparse"):
        assert rec[f"{char}/broken"].status == "failed"
        assert "broken.trc" in rec[f"{char}/broken"].error
        assert rec[f"{char}/stranger"].status == "uncovered"
        assert "stranger.trc: none of the map's markers are in the take" in rec[f"{char}/stranger"].error
        assert not (out / char / "broken").exists() and not (out / char / "stranger").exists()
        assert not list((out / char).glob(".*"))  # no staging folder left
    rows = {r.character: r for r in res.summary}
    good = len(archive["good"])
    for char in ("demo", "sparse"):
        r = rows[char]
        assert (r.takes, r.done, r.skipped, r.failed) == (good + 2, good, 0, 1)
        assert r.uncovered == (("stranger", rec[f"{char}/stranger"].error),)
        assert r.frames == sum(90 + 30 * s for s in range(5))
        assert dict(r.failures)["broken"] == rec[f"{char}/broken"].error
        rms = [rec[f"{char}/{Path(n).stem}"] for n in archive["good"]]
        expect = np.sqrt(sum(x.frames * x.residual_rms ** 2 for x in rms) / sum(x.frames for x in rms))
        assert r.residual_rms == pytest.approx(expect)
        assert r.worst[0][1] == max(x.residual_rms for x in rms)
    text = (out / batch.SUMMARY_FILE).read_text()
    assert "broken: " in text and rec["demo/broken"].error in text
    state = json.loads((out / batch.STATE_FILE).read_text())
    assert state["tasks"]["demo/broken"]["status"] == "failed"
    assert state["tasks"]["demo/broken"]["error"] == rec["demo/broken"].error
    assert state["tasks"]["demo/take0"]["digest"] == rec["demo/take0"].digest
    assert state["tasks"]["demo/stranger"]["status"] == "uncovered"
    table = batch.format_summary(res.summary)
    assert f"failed: demo/broken: {rec['demo/broken'].error}" in table
    lines = table.splitlines()
    assert lines[0].split() == ["character", "takes", "done", "skipped", "failed", "not", "covered", "frames",
                                "residual", "RMS", "worst", "takes"]
    assert lines[2].split()[:6] == ["demo", "7", "5", "0", "1", "1"]
    assert [ln for ln in lines if "stranger" in ln] == [
        f"not covered, left out: {c}/stranger: {rec[f'{c}/stranger'].error}" for c in ("demo", "sparse")]
    import csv

    rows = list(csv.DictReader((out / batch.SUMMARY_FILE).open()))
    assert rows[0]["uncovered"] == "1" and rows[0]["uncovered_takes"] == f"stranger: {rec['demo/stranger'].error}"


def test_rerun_skips_unchanged_and_redoes_what_changed(archive, cluster, reference, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(reference["out"], out)
    stamp = {p: p.stat().st_mtime_ns for p in out.glob("*/*/weights.csv")}
    res = batch.run([archive["takes"]], archive["chars"], out, scheduler=cluster.scheduler_address)
    # the complete, unchanged tasks are skipped, the uncovered pairs known as such; only the failed take runs again
    assert sorted(r.key for r in res.ran) == ["demo/broken", "sparse/broken"]
    assert {r.key: r.ran for r in res.records if r.status == "uncovered"} == {"demo/stranger": False,
                                                                               "sparse/stranger": False}
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/*/weights.csv")} == stamp
    assert {r.character: r.skipped for r in res.summary} == {"demo": 5, "sparse": 5}
    # editing one character's file redoes its tasks only; one take's bytes, that take's
    chars = tmp_path / "chars"
    shutil.copytree(archive["chars"][0].parent, chars)
    (chars / "sparse.toml").write_text((chars / "sparse.toml").read_text().replace("l1 = 0.01", "l1 = 0.02"))
    takes = tmp_path / "takes"
    shutil.copytree(archive["takes"], takes)
    (takes / "broken.trc").unlink()
    (takes / "stranger.trc").unlink()
    with open(takes / "take0.trc", "a") as fh:
        fh.write("\n")
    res = batch.run([takes], [chars / "demo.toml", chars / "sparse.toml"], out, scheduler=cluster.scheduler_address)
    ran = sorted(r.key for r in res.ran)
    assert ran == ["demo/take0"] + [f"sparse/{Path(n).stem}" for n in archive["good"]]
    assert all(r.status in ("done", "skipped") for r in res.records), [r.error for r in res.records]
    # an option of the run is part of every task's hash
    res = batch.run([takes], [chars / "demo.toml"], out, scheduler=cluster.scheduler_address, options={"lowpass": 4})
    assert len(res.ran) == 5 and res.count("skipped") == 0


def test_cli_starts_a_local_cluster_of_two_workers(archive, tmp_path, capsys):
    from facebank.cli import main

    out = tmp_path / "cli"
    rc = main(["batch", str(archive["takes"] / "take0.trc"), str(archive["takes"] / "take1.trc"),
               "--character", str(archive["chars"][0]), "--character", str(archive["chars"][1]), "-o", str(out),
               "--workers", "2", "--dashboard", "127.0.0.1:0", "--no-progress", "--glb", "--usda", "--obj-frames", "0,5"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "4 tasks (2 takes x 2 characters): 4 to run, 0 complete and unchanged" in text
    assert "dashboard: http://127.0.0.1:" in text
    assert "ran 4 tasks on 2 workers" in text
    assert f"summary: {out / batch.SUMMARY_FILE}" in text
    folder = out / "sparse" / "take1"
    assert (folder / "character.glb").stat().st_size > 0
    objs = sorted(p.name for p in (folder / "obj").iterdir())
    assert len(objs) == 2 and objs[0].startswith("frame_0") and objs[1].endswith("5.obj")
    data = json.loads((folder / batch.TASK_FILE).read_text())
    assert set(data["files"]) >= {"weights.csv", "confidence.csv", "character.glb", "character.usda", f"obj/{objs[0]}"}
    from pxr import Usd, UsdSkel

    stage = Usd.Stage.Open(str(folder / "character.usda"))
    anim = next(UsdSkel.Animation(p) for p in stage.Traverse() if p.IsA(UsdSkel.Animation))
    names = (folder / "weights.csv").read_text().splitlines()[0].split(",")[2:]
    assert list(anim.GetBlendShapesAttr().Get()) == names
    # the same command again: nothing to run, said so, no cluster started
    args = ["batch", str(archive["takes"] / "take0.trc"), str(archive["takes"] / "take1.trc"), "--character",
            str(archive["chars"][0]), "--character", str(archive["chars"][1]), "-o", str(out), "--no-progress",
            "--glb", "--usda", "--obj-frames", "0,5"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "nothing to run: every task is complete and unchanged (0 done, 0 failed, 4 skipped)" in text, text
    assert "dashboard" not in text


def test_strict_fails_a_take_the_map_cannot_cover(archive, cluster, tmp_path, capsys):
    """``facebank batch`` leaves an uncovered pair out (exit 0, one line each in the summary, known as such
    on a re-run); ``--strict`` fails it (exit 1)."""
    from facebank.cli import main

    out = tmp_path / "out"
    args = ["batch", str(archive["takes"] / "take0.trc"), str(archive["takes"] / "stranger.trc"), "--character",
            str(archive["chars"][0]), "--character", str(archive["chars"][1]), "-o", str(out), "--scheduler",
            cluster.scheduler_address, "--no-progress"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "ran 4 tasks on 2 workers" in text and "(2 done, 0 failed, 0 skipped, 2 not covered)" in text, text
    left = [ln for ln in text.splitlines() if ln.startswith("not covered, left out: ")]
    assert [ln.split(": ")[1] for ln in left] == ["demo/stranger", "sparse/stranger"]
    assert all("stranger.trc: none of the map's markers are in the take" in ln for ln in left)
    assert main(args) == 0  # nothing changed: nothing runs, the pairs are still left out
    text = capsys.readouterr().out
    assert "4 tasks (2 takes x 2 characters): 0 to run, 2 complete and unchanged, 2 known not covered" in text
    assert "nothing to run" in text and "(0 done, 0 failed, 2 skipped, 2 not covered)" in text, text
    assert main(args + ["--strict"]) == 1
    text = capsys.readouterr().out
    assert "(0 done, 2 failed, 2 skipped)" in text, text
    assert "failed: demo/stranger: " in text and "not covered, left out" not in text


def test_a_relative_out_is_the_driver_s_folder_on_every_worker(archive, cluster, tmp_path, monkeypatch):
    """The cluster's workers run in the folder they were started in, not the driver's: a relative -o
    (and its staging folders, FBX or not) is the driver's folder on every one of them."""
    monkeypatch.chdir(tmp_path)
    res = batch.run([archive["takes"] / "take0.trc"], archive["chars"], "rel/out", scheduler=cluster.scheduler_address)
    assert [r.status for r in res.records] == ["done", "done"]
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.glob("rel/out/*/*/weights.csv")) == [
        "rel/out/demo/take0/weights.csv", "rel/out/sparse/take0/weights.csv"]


def test_a_run_removes_staging_folders_whose_writer_is_gone(archive, cluster, tmp_path):
    """Staging folders are named after their writer (host, pid). At the start of a run those of a process
    gone from this host are removed (and those of an older facebank, without a writer in the name); a live
    writer's stay; another host's stay while no cluster says whether its worker lives, and go once one does."""
    import socket

    out = tmp_path / "out"
    gone = subprocess.Popen(["true"])
    gone.wait()
    host = socket.gethostname()
    names = {"dead": f".take0.partial-{host}-{gone.pid}-0badc0de", "old": f".take1.old-{host}-{gone.pid}-0badc0de",
             "legacy": ".take0.partial-1234abcd", "live": f".take1.partial-{host}-{os.getpid()}-00c0ffee",
             "remote": ".take0.partial-elsewhere-4242-feedface"}
    for n in names.values():
        (out / "demo" / n).mkdir(parents=True)
        (out / "demo" / n / "weights.csv").write_bytes(b"x" * 1000)
    take = archive["takes"] / "take0.trc"
    res = batch.run([take], archive["chars"][:1], out, scheduler=cluster.scheduler_address)
    assert [r.status for r in res.records] == ["done"]
    left = sorted(p.name for p in (out / "demo").glob(".*"))
    assert left == sorted([names["live"]])  # the cluster's workers are not "elsewhere": that one is gone too
    (out / "demo" / names["remote"]).mkdir()
    (out / "demo" / names["dead"]).mkdir()
    res = batch.run([take], archive["chars"][:1], out, scheduler=cluster.scheduler_address)
    assert [r.status for r in res.records] == ["skipped"]  # no task, no cluster asked: the remote one stays
    assert sorted(p.name for p in (out / "demo").glob(".*")) == sorted([names["live"], names["remote"]])


def test_manifests_carry_names_characters_and_per_take_options(archive, cluster, reference, tmp_path):
    from facebank.cli import main

    takes = archive["takes"]
    (tmp_path / "m.toml").write_text(
        f'[options]\nlowpass = 4.0\n\n[[take]]\npath = "{takes / "take0.trc"}"\nname = "first"\n'
        f'characters = ["sparse"]\n\n[[take]]\npath = "{takes / "take2.trc"}"\nlowpass = 10\nneutral_frame = 3\n')
    (tmp_path / "m.csv").write_text(f"# a CSV manifest\ntake,name,characters,l1,units\n"
                                    f"{takes / 'take4.csv'},csvtake,demo,0.02,mm\n")
    out = tmp_path / "out"
    said = []
    res = batch.run([tmp_path / "m.toml", tmp_path / "m.csv"], archive["chars"], out,
                    scheduler=cluster.scheduler_address, log=said.append)
    assert sorted(r.key for r in res.records) == ["demo/csvtake", "demo/take2", "sparse/first", "sparse/take2"]
    assert said[0] == ("4 tasks (3 takes x 2 characters = 6 pairs, 2 left out by the manifests' characters): "
                       "4 to run, 0 complete and unchanged")
    assert all(r.status in ("done", "skipped") for r in res.records), [r.error for r in res.records]
    # each task's options are those of `facebank solve` with the same flags
    for char, take, folder, flags in (("sparse", "take0.trc", "first", ["--lowpass", "4"]),
                                      ("demo", "take2.trc", "take2", ["--lowpass", "10", "--neutral-frame", "3"]),
                                      ("demo", "take4.csv", "csvtake", ["--l1", "0.02", "--units", "mm"])):
        solo = tmp_path / f"solo-{folder}"
        path = archive["chars"][0 if char == "demo" else 1]
        assert main(["solve", str(path), str(takes / take), "-o", str(solo), *flags]) == 0
        assert (out / char / folder / "weights.csv").read_bytes() == (solo / "weights.csv").read_bytes(), folder
    ref = reference["out"] / "demo" / "take2" / "weights.csv"
    assert (out / "demo" / "take2" / "weights.csv").read_bytes() != ref.read_bytes()


@pytest.mark.parametrize("text, match", [
    ('[[take]]\npath = "missing.trc"\n', r"m\.toml: take\[0\]: take 'missing.trc': no such file"),
    ('[[take]]\npath = "{t}"\nlowpas = 4\n', r"m\.toml: take\[0\]: unknown option 'lowpas' \(did you mean \"lowpass\"\?\)"),
    ('[[take]]\npath = "{t}"\nl1 = -1\n', r"take\[0\]: l1: expected a number >= 0, got -1"),
    ('[[take]]\npath = "{t}"\nrigid = "maybe"\n', r"take\[0\]: rigid: expected true or false, got 'maybe'"),
    ('[[take]]\npath = "{t}"\ncharacters = ["hero"]\n', r"characters: unknown character 'hero'.*; the run has demo"),
    ('[[take]]\npath = "{t}"\nname = "../up"\n', r"name '../up': expected a folder name"),
    ('[[take]]\npath = "{t}"\nneutral_frame = 1\nneutral_take = "{t}"\n', r"give one neutral, not both"),
    ('[takes]\npath = "{t}"\n', r"m\.toml: not a batch manifest: no \[\[take\]\] tables"),
    ('[[take]]\npath = "{t}"\n[extra]\n', r"m\.toml: unknown table 'extra'"),
])
def test_manifest_errors_name_the_file_row_and_option(archive, tmp_path, text, match):
    (tmp_path / "m.toml").write_text(text.replace("{t}", str(archive["takes"] / "take0.trc")))
    with pytest.raises(FacebankError, match=match):
        batch.run([tmp_path / "m.toml"], archive["chars"][:1], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_input_errors_are_refused_before_anything_runs(archive, tmp_path, capsys):
    from facebank.cli import main

    takes, demo = archive["takes"], archive["chars"][0]
    csvm = tmp_path / "m.csv"
    csvm.write_text(f"take,lowpass,colour\n{takes / 'take0.trc'},4,red\n")
    twice = tmp_path / "twice.toml"
    twice.write_text(f'[[take]]\npath = "{takes / "take0.trc"}"\nlowpass = 3\n')
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        (tmp_path / d / "same.trc").write_bytes((takes / "take0.trc").read_bytes())
    twin = tmp_path / "twin.toml"
    twin.write_text(demo.read_text().replace('map = "map.toml"', f'map = "{demo.parent / "map.toml"}"')
                    .replace('source = "bank"', f'source = "{demo.parent / "bank"}"'))
    cases = [
        ([tmp_path / "nope.trc"], [demo], {}, r"nope\.trc: no such file or folder"),
        ([empty], [demo], {}, r"empty: the folder holds no take"),
        ([demo.parent / "bank" / "neutral.obj"], [demo], {}, r"neutral\.obj: not a take"),
        ([tmp_path / "a", tmp_path / "b"], [demo], {}, r"take name 'same': both .* name them apart in a manifest"),
        ([csvm], [demo], {}, r"m\.csv: line 1: unknown column 'colour'"),
        ([takes / "take0.trc", twice], [demo], {}, r"take0\.trc: listed twice .* with other options or characters"),
        ([demo], [demo], {}, r"demo\.toml: not a batch manifest: no \[\[take\]\] tables \(a character file\? "
                             r"pass characters with --character\)"),
        ([takes], [], {}, r"no character: pass --character"),
        ([takes], [tmp_path / "c.toml"], {}, r"--character .*c\.toml: no such file"),
        ([takes], [demo, twin], {}, r"the name 'demo' is also .*demo\.toml's; characters need distinct names"),
        ([takes], [demo], {"workers": 2, "scheduler": "tcp://127.0.0.1:1"}, r"--workers: the cluster at"),
        ([takes], [demo], {"workers": 0}, r"--workers: expected a whole number >= 1"),
        ([takes], [demo], {"scheduler": "127.0.0.1:1"}, r"--scheduler: expected an address like tcp://HOST:8786"),
        ([takes], [demo], {"options": {"smoth": 1}}, r"options: unknown option 'smoth' \(did you mean \"smooth\"\?\)"),
        ([takes], [demo], {"obj": "0:x"}, r"--obj-frames: '0:x' is not a frame number"),
    ]
    for inputs, chars, kw, match in cases:
        with pytest.raises(FacebankError, match=match):
            batch.run(inputs, chars, tmp_path / "out", **kw)
    assert not (tmp_path / "out").exists()
    # an unreachable scheduler is a one-line error too
    with pytest.raises(FacebankError, match=r"--scheduler tcp://127\.0\.0\.1:9: cannot reach a Dask scheduler"):
        batch.run([takes / "take0.trc"], [demo], tmp_path / "out", scheduler="tcp://127.0.0.1:9", timeout=2)
    # the CLI prints the line and exits 2
    assert main(["batch", str(tmp_path / "nope.trc"), "--character", str(demo), "-o", str(tmp_path / "o2")]) == 2
    assert "facebank batch: error: " in capsys.readouterr().err
    assert main(["batch", str(takes), "--character", str(demo), "--obj", "--obj-frames", "1", "-o",
                 str(tmp_path / "o3")]) == 2
    assert "--obj and --obj-frames: give one" in capsys.readouterr().err
    assert main(["batch", str(takes), "--character", str(demo), "--scheduler", "tcp://127.0.0.1:9", "--dashboard",
                 "127.0.0.1:0", "-o", str(tmp_path / "o4")]) == 2
    assert "--dashboard: the cluster at tcp://127.0.0.1:9 has its own dashboard" in capsys.readouterr().err
    # a manifest inside a searched folder is neither a take nor silently dropped
    (tmp_path / "a" / "list.csv").write_text(f"take\n{takes / 'take0.trc'}\n")
    with pytest.raises(FacebankError, match=r"list\.csv: a manifest inside the searched folder"):
        batch.run([tmp_path / "a"], [demo], tmp_path / "out")


def test_dask_scheduler_and_workers_survive_a_killed_worker_then_resume(archive, reference, tmp_path):
    """A real `dask scheduler` + two `dask worker`s: one worker is killed mid-run and its tasks rerun on
    the other; then a run whose driver is killed mid-way is resumed: only the missing tasks run, and the
    outputs equal a clean run's."""
    address, procs = start_dask(tmp_path, 2)
    try:
        from distributed import Client

        with Client(address, timeout=30) as client:
            pids = client.run(os.getpid)  # worker address -> pid
        victim = next(p for p in procs[1:] if p.pid in pids.values())
        out = tmp_path / "killed-worker"
        seen = []

        import socket

        stage = out / "demo" / f".take0.partial-{socket.gethostname()}-{victim.pid}-0badc0de"

        def kill_after_first(rec):  # the victim dies right after its first result reaches the driver
            seen.append(rec)
            mine = [r for r in seen if r.data.get("worker", "").endswith(f":{victim.pid}")]
            if len(mine) == 1 and rec is mine[0]:
                stage.mkdir()  # as if it were killed while writing its next task
                (stage / "weights.csv").write_bytes(b"x" * 1000)
                os.kill(victim.pid, signal.SIGKILL)

        res = batch.run([archive["takes"]], archive["chars"], out, scheduler=address, on_result=kill_after_first)
        assert victim.wait(timeout=10) == -signal.SIGKILL
        on_victim = [r.key for r in seen if r.data.get("worker", "").endswith(f":{victim.pid}")]
        assert 1 <= len(on_victim) <= 2  # its first result, maybe one more already on the wire; the rest moved
        assert not stage.exists() and not list(out.glob("*/.*"))  # the killed worker's staging folder is gone
        assert {r.key: r.status for r in res.records} == {r.key: r.status for r in reference["result"].records}
        assert outputs(out) == outputs(reference["out"])
        assert len(seen) == len(res.records)

        # an interrupted run: the driver (the CLI) is killed once some tasks are complete
        out = tmp_path / "interrupted"
        cmd = [sys.executable, "-m", "facebank", "batch", str(archive["takes"]), "--character", str(archive["chars"][0]),
               "--character", str(archive["chars"][1]), "-o", str(out), "--scheduler", address, "--no-progress"]
        driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while len(list(out.glob(f"*/*/{batch.TASK_FILE}"))) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        driver.send_signal(signal.SIGKILL)
        driver.wait(timeout=10)
        complete, since = set(), time.monotonic()
        while time.monotonic() - since < 1.0:  # a task in flight when the driver died may still finish
            now = {p.parent.relative_to(out).as_posix() for p in out.glob(f"*/*/{batch.TASK_FILE}")}
            if now != complete or list(out.glob("*/.*.partial-*")):
                complete, since = now, time.monotonic()
            time.sleep(0.05)
        assert 3 <= len(complete) < 10
        res = batch.run([archive["takes"]], archive["chars"], out, scheduler=address)
        assert {r.key for r in res.records if r.status == "skipped"} == complete
        assert {r.key for r in res.ran} == {r.key for r in reference["result"].records} - complete
        assert outputs(out) == outputs(reference["out"])
        assert not list(out.glob("*/.*")) and not (out / ".batch.lock").exists()
    finally:
        stop(procs)


def test_character_that_differs_on_a_worker_is_refused(archive, tmp_path):
    """The worker checks the character's files against the driver's hash (a cluster without a shared
    filesystem, or a file edited mid-run), and the task fails saying so."""
    task = batch._Task(key="demo/take0", take_path=str(archive["takes"] / "take0.trc"), take_name="take0",
                       take_digest=batch.file_digest(archive["takes"] / "take0.trc"),
                       character_path=str(archive["chars"][0]), character_name="demo", character_digest="0" * 40,
                       options={}, outputs={}, out_dir=str(tmp_path / "demo" / "take0"), digest="x")
    rec = batch._run_task(task)
    assert rec["status"] == "failed" and "differs on this worker" in rec["error"]
    assert not (tmp_path / "demo").exists() or not any((tmp_path / "demo").iterdir())


def test_a_folder_s_repeated_stems_get_distinct_names(archive, tmp_path):
    """An archive of day folders with take01 in each, and one take in two formats, needs no manifest."""
    import shutil

    root = tmp_path / "archive"
    for day in ("day1", "day2"):
        (root / day).mkdir(parents=True)
        shutil.copy(archive["takes"] / "take0.trc", root / day / "take01.trc")
    shutil.copy(archive["takes"] / "take1.trc", root / "solo.trc")
    shutil.copy(archive["takes"] / "take0.trc", root / "twice.trc")
    shutil.copy(archive["takes"] / "take4.csv", root / "twice.csv")
    names = {t.name: t.path.relative_to(root.resolve()).as_posix() for t in batch.collect_takes([root])}
    assert names == {"day1-take01": "day1/take01.trc", "day2-take01": "day2/take01.trc", "solo": "solo.trc",
                     "twice-csv": "twice.csv", "twice-trc": "twice.trc"}


def test_the_shared_animface_folder_is_an_archive_as_it_is(animface_dir):
    names = sorted(t.name for t in batch.collect_takes([animface_dir]))
    assert names == ["CheeksMoCap-c3d", "CheeksMoCap-trc", "EyebrowsMoCap-c3d", "EyebrowsMoCap-trc"]
