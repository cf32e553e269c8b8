"""Monte Carlo from Python: the single run is `calc mc --format json`, and
4 shards, run in this process, on the command line or on a local Dask
cluster of 2 workers, merge to it bit for bit."""

import importlib.util
import json

import pytest

import calc
from conftest import REFERENCE, ROOT, cli

MODEL = "models/space_stable_18pos.cal"
RUN = dict(trials=64, seed=7, stage="coarse")


def cli_single() -> str:
    return cli("mc", MODEL, "--trials", "64", "--seed", "7", "--stage", "coarse", "--format", "json").stdout


def test_single_run_is_calc_mc(reference):
    r = reference.mc(**RUN)
    assert r.to_json() == cli_single()
    params = r.params
    assert len(params) == len(r.to_dict()["params"])
    assert params["rms"].dtype == "float64"
    assert "<table" in r._repr_html_()


def test_four_shards_in_process_merge_exactly(reference):
    parts = [reference.mc(**RUN, shard=(i, 4)) for i in range(4)]
    assert [p.shard for p in parts] == [(i, 4) for i in range(4)]
    assert calc.mc_merge(parts).to_json() == cli_single()
    # Any order.
    assert calc.mc_merge(parts[::-1]).to_json() == cli_single()


def test_python_and_command_line_parts_merge_together(reference, tmp_path):
    files = []
    for i in range(2):
        f = tmp_path / f"cli{i}.json"
        cli("mc", MODEL, "--trials", "64", "--seed", "7", "--stage", "coarse", "--shard", f"{i}/4", "--out", str(f))
        files.append(f)
    mine = tmp_path / "py2.json"
    reference.mc(**RUN, shard=(2, 4)).save(mine)
    last = reference.mc(**RUN, shard=(3, 4))
    assert calc.mc_merge([*files, mine, last]).to_json() == cli_single()
    # The command line merges parts Python wrote.
    last_file = tmp_path / "py3.json"
    last.save(last_file)
    merged = cli("mc", "merge", *map(str, files), str(mine), str(last_file), "--format", "json")
    assert merged.stdout == cli_single()
    three = cli("mc", "merge", *map(str, files), str(mine), check=False)
    assert three.returncode == 2 and "shard 3/4 missing" in three.stderr
    assert calc.McPart.load(mine).shard == (2, 4)


def test_merge_refuses_mismatched_parts(reference):
    p = [reference.mc(**RUN, shard=(i, 2)) for i in range(2)]
    with pytest.raises(calc.DataError, match="shard 1/2 missing"):
        calc.mc_merge(p[:1])
    with pytest.raises(calc.DataError, match="given twice"):
        calc.mc_merge([p[0], p[0], p[1]])
    other = reference.mc(trials=64, seed=8, stage="coarse", shard=(1, 2))
    with pytest.raises(calc.DataError, match="seeds"):
        calc.mc_merge([p[0], other])
    more = reference.mc(trials=65, seed=7, stage="coarse", shard=(1, 2))
    with pytest.raises(calc.DataError, match="trial counts"):
        calc.mc_merge([p[0], more])


def load_example():
    spec = importlib.util.spec_from_file_location("mc_dask", ROOT / "python" / "examples" / "mc_dask.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_four_shards_on_a_local_dask_cluster_of_two_workers():
    distributed = pytest.importorskip("dask.distributed")
    example = load_example()
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster, distributed.Client(cluster) as client:
        assert len(client.scheduler_info()["workers"]) == 2
        report = example.run_sharded(
            client, str(REFERENCE), RUN["trials"], 4, seed=7, stage="coarse", threads=1, timeout=300
        )
    assert report.to_json() == cli_single()


def test_example_script_runs_end_to_end(tmp_path):
    pytest.importorskip("dask.distributed")
    example = load_example()
    out = tmp_path / "report.json"
    assert example.main([str(REFERENCE), "--trials", "64", "--seed", "7", "--stage", "coarse",
                         "--shards", "4", "--workers", "2", "--threads", "1", "--out", str(out)]) == 0
    assert out.read_text() == cli_single()


def test_every_stage_of_the_reference_model_shards_exactly(reference):
    # All seven stages, the later ones with each trial's own target: 4
    # trials over 4 shards of one trial each.
    want = cli("mc", MODEL, "--trials", "4", "--seed", "3", "--format", "json").stdout
    parts = [reference.mc(4, seed=3, shard=(i, 4)) for i in range(4)]
    assert calc.mc_merge(parts).to_json() == want
