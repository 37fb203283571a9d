"""benchmarks/paper_render.py: the tables and ordering notes of docs/results.md follow the cached measurements."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from paper_render import Results, main_table, ordering_notes  # noqa: E402
from paper_rows import MAIN_ROWS, TASKS  # noqa: E402


def _row(arch, recipe, seed, succ, ol=0.01):
    plan = {"w_bits": 4.0, "a_bits": 4.0, "w_formats": ["nvfp4"], "a_formats": ["nvfp4"], "weight_bytes": 100,
            "weight_bytes_bf16": 400, "protected": {}, "allocation_jaccard": None}
    if recipe == "fp16":
        plan.update(w_bits=16.0, a_bits=16.0, w_formats=["fp32"], a_formats=["fp32"], weight_bytes=400)
    tasks = {t: {"success_mean": succ[i], "final_dist_mean": 0.1, "steps_to_success_mean": 50.0,
                 "episodes_per_seed": 8, "outcomes": None, "expert_chunk_rel_mse": 0.05,
                 "open_loop": {"rel_mse": 0.0 if recipe == "fp16" else ol, "noise_floor_rel_mse": 0.1}}
             for i, t in enumerate(TASKS)}
    return {"arch": arch, "recipe": recipe, "seed": seed, "status": "ok", "plan": plan, "tasks": tasks}


def _results(arch, success_by_recipe, ol_by_recipe=None):
    seeds = [42, 43, 44]
    rows = []
    for recipe, per_seed in success_by_recipe.items():
        for s, succ in zip(seeds, per_seed):
            rows.append(_row(arch, recipe, s, succ, (ol_by_recipe or {}).get(recipe, 0.01)))
    return Results(rows, seeds)


@pytest.mark.parametrize("arch", ["fastwam", "lingbot_va"])
def test_notes_say_where_quantwams_loses(arch):
    res = _results(arch, {"fp16": [(0.9, 0.7)] * 3, "quantwams": [(0.5, 0.3)] * 3, "rtn-w4a4": [(0.2, 0.1)] * 3,
                          "gptq-w4a16": [(0.8, 0.7)] * 3},
                   {"quantwams": 0.05, "rtn-w4a4": 0.2, "gptq-w4a16": 0.01})
    notes = ordering_notes(res, arch)
    assert "Full precision 80.0 > GPTQ 75.0 > QuantWAMs 40.0 > RTN (naive) 15.0" in notes
    assert "**QuantWAMs does not beat GPTQ**" in notes
    assert "QuantWAMs beats RTN (naive) by 25.0 points" in notes
    assert "Closer to FP than QuantWAMs in open loop (beyond the seed std): GPTQ" in notes


def test_table_rows_carry_measured_success_and_refusals():
    res = _results("lingbot_va", {"fp16": [(0.5, 0.25), (0.75, 0.25), (1.0, 0.25)]})
    res.by[("lingbot_va", "quantwams")] = {s: {"arch": "lingbot_va", "recipe": "quantwams", "seed": s,
                                               "status": "not compilable", "error": "PipelineError: no | way"}
                                           for s in res.seeds}
    lines = main_table(res, "lingbot_va")
    fp = next(x for x in lines if "(`fp16`)" in x)
    assert "| 75.0 ± 25.0 | 25.0 ± 0.0 | 50.0 ± 12.5 |" in fp
    q = next(x for x in lines if "(`quantwams`)" in x)
    assert "n/a: PipelineError: no / way" in q          # the compiler's reason, table-safe
    assert sum("not run" in x for x in lines) == len(MAIN_ROWS) - 2     # the rows with no cached unit


def test_driver_stores_units_and_renders_from_them_alone(tmp_path, monkeypatch):
    """One real unit (compile + closed loop): its result lands under --results; a --tables-only render from those
    files alone (the artifacts deleted) reproduces the table and the replay audit's decision."""
    import shutil
    import paper_tables
    monkeypatch.chdir(tmp_path)
    args = ["--episodes", "1", "--seeds", "42", "--archs", "fastwam", "--recipes", "quantwams", "--calib-size", "4",
            "--open-loop-trajectories", "2", "--results", str(tmp_path / "res"), "--workdir", str(tmp_path / "w")]
    assert paper_tables.main(args + ["--out", "a.md"]) == 0
    units = list((tmp_path / "res").glob("fastwam__quantwams__s42__*.json"))
    assert len(units) == 1
    shutil.rmtree(tmp_path / "w")
    assert paper_tables.main(args + ["--out", "b.md", "--tables-only"]) == 0
    a, b = (tmp_path / "a.md").read_text(), (tmp_path / "b.md").read_text()
    row = next(x for x in a.splitlines() if "(`quantwams`)" in x and "not run" not in x)
    assert row in b.splitlines()
    assert "seed 42 action: synthetic incumbent" in b
    # a cached refusal stays until --retry-refused asks the compiler again (the cache key holds no code version)
    unit = json.loads(units[0].read_text())
    units[0].write_text(json.dumps({**unit, "status": "not compilable", "error": "PipelineError: stale refusal"}))
    assert paper_tables.main(args + ["--out", "c.md"]) == 0
    assert "stale refusal" in (tmp_path / "c.md").read_text()
    assert paper_tables.main(args + ["--out", "d.md", "--retry-refused"]) == 0
    assert row in (tmp_path / "d.md").read_text().splitlines()
    assert json.loads(units[0].read_text())["status"] == "ok"
    units[0].unlink()
    assert paper_tables.main(args + ["--out", "e.md", "--tables-only"]) == 0
    assert "(`quantwams`) | - | not run" in (tmp_path / "e.md").read_text()


def test_partial_seeds_are_not_shown_as_refusals():
    """A row measured on some protocol seeds only says so (it is neither 'n/a' nor 'not run'), and the LingBot-VA
    columns of the ablation tables carry its measured open-loop error."""
    from paper_render import render
    from paper_rows import SALIENCY
    sal = SALIENCY[0][1]
    res = _results("lingbot_va", {"fp16": [(0.0, 0.0)] * 3, sal: [(0.0, 0.0)] * 3, "ablate-gran-element": [(0, 0)]},
                   {sal: 0.0123, "ablate-gran-element": 0.02})
    assert res.status("lingbot_va", "ablate-gran-element") == ("partial", "seed 42 only")
    meta = {"command": "x", "date": "d", "commit": "c", "machine": "m", "wall": "w", "seeds": res.seeds,
            "episodes": 1, "lingbot_episodes": 1, "calib_size": 4, "audits": [],
            "checkpoint": {"fastwam": "ck", "lingbot_va": "ck"}}
    doc = render(res, meta).splitlines()
    el = next(x for x in doc if "(`ablate-gran-element`" in x)
    assert el.endswith("| 0.02 (seed 42 only) |") and "n/a" not in el
    s = next(x for x in doc if f"(`{sal}`)" in x)
    assert "| 0.0123 ± 0 |" in s            # LingBot-VA's open loop, beside Fast-WAM's (not run) cells
