"""experiments/report.py on synthetic results.json files with known numbers; experiments/sweep.py on a tiny grid."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import ENV, ROOT, load_script, run_python

import envs

report = load_script(ROOT / "experiments" / "report.py")
sweep = load_script(ROOT / "experiments" / "sweep.py")

# -- report -----------------------------------------------------------------------------------------------------
# Walker, 8 test episodes per seed. Reparam: seeds 1, 2, 3 with returns BASE + 10 * (seed - 1); Vanilla: seeds 1, 2
# (seed 3 missing) with returns BASE - 300 + 10 * (seed - 1).
BASE = [10.0, 100.0, 104.0, 106.0, 108.0, 110.0, 112.0, 500.0]
# mean(BASE) = 1150 / 8 = 143.75; IQM(BASE) = mean(104, 106, 108, 110) = 107 (int(8/4) = 2 dropped at each end);
# std(BASE) (ddof 0) = sqrt(mean((x - 143.75)^2)) -- computed below with numpy, shifts leave it unchanged.


def episode(ret, seed, walking_steps):
    return {
        "return": ret,
        "length": 1600,
        "terminated": False,
        "truncated": True,
        "params": [2.5, 0.0, 0.0],
        "seed": seed,
        "failure": "none",
        "pits": 2,
        "pits_encountered": 2,
        "pit_falls": 1 if ret < 100 else 0,  # 1 episode of BASE (10) -> pit-fall ratio 1 / 16 = 0.0625
        "walking_steps": walking_steps,
        "distance": 10.0,
    }


def test_a_run_with_a_variant_of_its_methods_defaults_is_a_method_of_its_own():
    run = {"method": "reverse", "args": {}}
    assert report.run_method(run) == "reparam-r"
    run["args"] = {"bound_rule": "normalized", "beta_pull": True, "policy": "beta", "norm_reward": True}
    assert report.run_method(run) == "reparam-r+normalized+pull+beta+normrew"
    assert report.label("vanilla+beta+normrew") == "Vanilla (Beta policy, reward scaling)"
    assert report.run_method({"method": "vanilla", "args": {"policy": "tanh-mean"}}) == "vanilla+tanhmean"
    assert report.label("vanilla+tanhmean") == "Vanilla (tanh mean)"
    assert report.run_method({"method": "vanilla", "args": {"box_coef": 1.0}}) == "vanilla+box"
    assert report.run_method({"method": "vanilla", "args": {"box_coef": 0.0}}) == "vanilla"
    assert report.label("reparam-m+normalized+box") == "Reparam-M (normalized, box penalty)"
    assert report.run_method({"method": "random", "args": {"psi_input": "unit"}}) == "random+unitpsi"
    assert report.run_method({"method": "random", "args": {"psi_input": "raw"}}) == "random"
    assert report.run_method({"method": "vanilla", "args": {"bound_rule": "paper", "policy": "gaussian"}}) == "vanilla"


def write_run(root, method, seed, shift, train_time_s, steps=(1000, 2000, 3000), upper=True, **run_args):
    records = [episode(r + shift, 100 + i, 10 * seed) for i, r in enumerate(BASE)]
    eval_curve = [(s, shift + s / 100, 1.0) for s in steps]
    bounds = lambda s: {"upper_f": 2.1 + s * 1e-5, "upper_rho": 0.02 + s * 1e-6, "upper_s": 0.001, "grad_f": -0.1}
    curriculum = [(s, bounds(s)) for s in steps] if upper else []  # Reparam-like bounds growing with the step
    return envs.write_results(
        root / f"walker__{method}__{seed}" / "results.json",
        args={"total_timesteps": 3000, "seed": seed, **run_args},
        env="walker",
        method=method,
        seed=seed,
        train_time_s=train_time_s,
        eval_curve=eval_curve,
        curriculum_curve=curriculum,
        best_step=steps[-1],
        test=envs.aggregate(records, "walker"),
        test_episodes=records,
        commit="synthetic",
    )


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for seed, t in ((1, 60.0), (2, 120.0), (3, 180.0)):
        write_run(root, "reparam", seed, 10.0 * (seed - 1), t)
    for seed in (1, 2):
        write_run(root, "vanilla", seed, -300.0 + 10.0 * (seed - 1), 30.0)  # logs bounds, as the real Vanilla does
    return root


def run_report(root, out, *extra):
    assert report.main([str(root), "--out", str(out), "--bootstrap", "500", *extra]) == 0
    return json.loads((out / "summary.json").read_text())


def md_row(path, first_cell):
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == first_cell:
            return cells
    raise AssertionError(f"no row {first_cell!r} in {path}:\n{path.read_text()}")


def test_a_variant_of_a_method_is_a_row_of_its_own_after_its_base(tmp_path):
    """Runs of two directories: the paper's rule and --bound-rule normalized (with and without --beta-pull) of one
    method are three rows, and Random is a reference of the orderings; --methods names variants."""
    paper_dir, norm_dir = tmp_path / "paper", tmp_path / "normalized"
    for seed in (1, 2):
        write_run(paper_dir, "reparam", seed, 0.0, 60.0)
        write_run(paper_dir, "random", seed, 40.0, 60.0, upper=False)
        write_run(norm_dir, "reparam", seed, 50.0, 60.0, bound_rule="normalized")
        write_run(norm_dir / "pull", "reparam", seed, 20.0, 60.0, bound_rule="normalized", beta_pull=True)
    argv = [str(paper_dir), str(norm_dir), "--out", str(tmp_path / "out"), "--bootstrap", "200", "--no-figures"]
    assert report.main(argv) == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())["envs"]["walker"]
    assert s["methods"] == ["random", "reparam", "reparam+normalized", "reparam+normalized+pull"]
    orderings = tmp_path / "out" / "orderings_walker.md"
    row = md_row(orderings, "Reparam (normalized)")
    assert row[1].startswith("+50") and row[2] == "n/a"  # against its own base: the paper says nothing
    assert "Δ vs Random [95% CI]" in orderings.read_text()
    # the paper's best method under each of its options is a reference: the paper's rule against the normalized one
    assert list(s["comparisons"]) == ["reparam", "reparam+normalized", "reparam+normalized+pull", "random"]
    assert s["comparisons"]["reparam+normalized"]["reparam"]["diff"] == pytest.approx(-50.0)
    assert md_row(orderings, "Random")[5].startswith("-10 [")  # Random 40 against Reparam (normalized) 50
    assert md_row(tmp_path / "out" / "paper_walker.md", "Reparam (normalized, beta pull)")[1].endswith("/ 127 ± 136")
    assert report.main([*argv[:2], "--out", str(tmp_path / "o2"), "--methods", "reparam+normalized", "--no-figures"]) == 0
    assert json.loads((tmp_path / "o2" / "summary.json").read_text())["envs"]["walker"]["methods"] == ["reparam+normalized"]
    with pytest.raises(SystemExit):
        report.main([*argv[:2], "--out", str(tmp_path / "o3"), "--methods", "reparam+fast"])


def test_a_variant_curve_takes_its_methods_colour_dashed():
    styles = report.line_styles(["vanilla", "reparam", "reparam+normalized", "reparam+normalized+pull", "random+x"])
    assert styles == {
        "vanilla": (0, "-"),
        "reparam": (1, "-"),
        "reparam+normalized": (1, "--"),
        "reparam+normalized+pull": (1, ":"),  # a second variant of that colour: a dash of its own
        "random+x": (2, "-"),  # its method is not in the report: a colour of its own
    }


def test_each_variant_is_compared_with_the_method_it_varies_on_the_seeds_both_ran(tmp_path):
    """reparam on seeds 1-4, reparam+normalized on 2-5 (+30, +30, -10 on the three shared seeds), its +pull on
    2-4 (-5 against normalized on each): the variants table pairs each with its one-option parent. A report without
    such a pair writes no variants table (older reports stay as they were)."""
    runs = tmp_path / "runs"
    for seed in (1, 2, 3, 4):
        write_run(runs / "paper", "reparam", seed, 10.0 * seed, 60.0)
    for seed, shift in ((2, 50.0), (3, 60.0), (4, 30.0), (5, 0.0)):
        write_run(runs / "norm", "reparam", seed, shift, 60.0, bound_rule="normalized")
    for seed, shift in ((2, 45.0), (3, 55.0), (4, 25.0)):
        write_run(runs / "pull", "reparam", seed, shift, 60.0, bound_rule="normalized", beta_pull=True)
    s = run_report(runs, tmp_path / "out", "--no-figures")["envs"]["walker"]
    norm, pull = s["variants"]["reparam+normalized"], s["variants"]["reparam+normalized+pull"]
    assert norm["parent"] == "reparam" and norm["seeds"] == [2, 3, 4] and norm["wins"] == 2
    assert norm["diff"] == pytest.approx((30.0 + 30.0 - 10.0) / 3) and norm["low"] < norm["diff"] < norm["high"]
    assert pull["parent"] == "reparam+normalized" and pull["diff"] == pytest.approx(-5.0) and pull["wins"] == 0
    assert "reparam" not in s["variants"]  # a base method is no variant
    table = tmp_path / "out" / "variants_walker.md"
    assert md_row(table, "Reparam (normalized)")[1:3] == ["Reparam", "2, 3, 4"]
    cells = md_row(table, "Reparam (normalized, beta pull)")
    assert cells[1:3] == ["Reparam (normalized)", "2, 3, 4"] and cells[3].startswith("-5 [") and cells[4] == "0/3"
    alone = run_report(runs / "norm", tmp_path / "alone", "--no-figures")["envs"]["walker"]
    assert "variants" not in alone and not (tmp_path / "alone" / "variants_walker.md").exists()


def test_report_numbers(synthetic, tmp_path, capsys):
    summary = run_report(synthetic, tmp_path)
    s = summary["envs"]["walker"]
    assert s["methods"] == ["vanilla", "reparam"] and s["seeds"] == [1, 2, 3]  # the paper's order
    rows = {r["method"]: r for r in s["rows"]}
    std = float(np.std(BASE))
    rep, van = rows["reparam"], rows["vanilla"]
    # Reparam: seed means 143.75, 153.75, 163.75 -> 153.75 +- 10 (ddof 1); IQMs 107, 117, 127 -> 117
    assert rep["mean"] == pytest.approx(153.75) and rep["std"] == pytest.approx(10.0)
    assert rep["iqm"] == pytest.approx(117.0) and rep["episode_std"] == pytest.approx(std)
    assert rep["train_time_min"] == pytest.approx(2.0)  # (60 + 120 + 180) / 3 s
    assert rep["metrics"]["walking_steps"] == pytest.approx(20.0)  # 10 * seed, mean over seeds 1-3
    assert rep["metrics"]["pit_fall_ratio"] == pytest.approx(1 / 16)
    # Vanilla: seed means -156.25, -146.25 -> -151.25 +- sqrt(50) = 7.07; IQMs -193, -183 -> -188; seed 3 missing
    assert van["mean"] == pytest.approx(-151.25) and van["std"] == pytest.approx(50**0.5)
    assert van["iqm"] == pytest.approx(-188.0) and van["missing_seeds"] == [3] and van["seeds"] == [1, 2]
    # the bootstrap interval holds the point estimate, and the clearly better method's interval lies above
    assert rep["ci_low"] <= rep["iqm"] <= rep["ci_high"] and van["ci_low"] <= van["iqm"] <= van["ci_high"]
    assert rep["ci_low"] > van["ci_high"]

    # the tables as written
    table = md_row(tmp_path / "table_walker.md", "Reparam")
    assert table[1:5] == ["2.00", "153.8 ± 10.0", f"{std:.1f}", "0.0625"]
    assert table[-1] == "20.0"
    assert md_row(tmp_path / "table_walker.md", "Vanilla (2/3 seeds)")[2] == "-151.2 ± 7.1"
    per_seed = md_row(tmp_path / "per_seed_walker.md", "Vanilla (2/3 seeds)")
    assert per_seed[1:] == [f"-156.2 ± {std:.1f}", f"-146.2 ± {std:.1f}", "—", f"-151.2 ± {std:.1f}"]
    lines = (tmp_path / "per_seed_walker.md").read_text().splitlines()
    iqm_rows = [line for line in lines if line.startswith("| (IQM)")]
    assert [c.strip() for c in iqm_rows[1].strip("|").split("|")] == ["(IQM)", "107.0", "117.0", "127.0", "117.0"]
    ci = md_row(tmp_path / "iqm_ci_walker.md", "Reparam")
    assert ci[1:4] == ["3", "24", "117.0"] and ci[4].startswith("[")
    assert "(ddof 1)" in (tmp_path / "table_walker.md").read_text()  # the convention is in the caption
    tex = (tmp_path / "table_walker.tex").read_text()
    assert r"153.8 $\pm$ 10.0" in tex and r"\begin{tabular}" in tex

    # the missing seed is a warning, in the output and in report.md
    err = capsys.readouterr().err
    assert "walker/vanilla: 2/3 seeds, missing seed(s) [3]" in err
    assert "missing seed(s) [3]" in (tmp_path / "report.md").read_text()
    # which commit every run comes from
    assert "`synthet`: Vanilla 1, Vanilla 2, Reparam 1, Reparam 2, Reparam 3." in (tmp_path / "report.md").read_text()
    assert summary["envs"]["walker"]["commits"] == {
        "synthet": ["Vanilla 1", "Vanilla 2", "Reparam 1", "Reparam 2", "Reparam 3"]
    }
    # ours beside the paper's table 2: Reparam's reward in the paper's ± convention (mean of the seeds' stds)
    paper = md_row(tmp_path / "paper_walker.md", "Reparam")
    assert paper[1] == f"154 ± {std:.0f} / 127 ± 136" and paper[2].startswith("117 [") and paper[2].endswith("] / 141")
    assert paper[3] == "0.0625 / 0.1093" and paper[-1] == "2.00 / 10.43"

    # the curriculum figure has a row for each method with a curriculum: not Vanilla, though its runs log bounds
    grid = {
        "walker": {
            m: {seed: envs.read_results(synthetic / f"walker__{m}__{seed}" / "results.json") for seed in s_rows["seeds"]}
            for m, s_rows in rows.items()
        }
    }
    assert report.curriculum_keys("walker", s, grid) == {"reparam": ["upper_"]}
    for name in ("eval_curves_walker.png", "curriculum_walker.png", "iqm_ci_walker.png"):
        assert (tmp_path / name).stat().st_size > 1000, name
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_expected_grid_and_aliases(synthetic, tmp_path, capsys):
    # "reverse" (the baseline's own name) is the paper's Reparam-R; --methods/--seeds flag what is not there at all
    root = tmp_path / "runs"
    shutil.copytree(synthetic, root / "sweep")
    write_run(root / "elsewhere", "reverse", 1, 0.0, 60.0)
    tmp_path = tmp_path / "out"
    summary = run_report(root, tmp_path, "--methods", "reparam,reparam-r,sprl", "--seeds", "1-4", "--no-figures")
    rows = {r["method"]: r for r in summary["envs"]["walker"]["rows"]}
    assert list(rows) == ["sprl", "reparam-r", "reparam"]  # the paper's order; vanilla is outside --methods
    assert rows["sprl"]["seeds"] == [] and rows["reparam-r"]["seeds"] == [1] and rows["reparam"]["missing_seeds"] == [4]
    assert md_row(tmp_path / "table_walker.md", "SPRL (no runs, 0/4 seeds)")[2] == "n/a"
    assert md_row(tmp_path / "table_walker.md", "Reparam-R (1/4 seeds)")
    err = capsys.readouterr().err
    assert "outside --methods: vanilla" in err and "walker/sprl: 0/4 seeds" in err
    assert not list(tmp_path.glob("*.png"))
    doc = (tmp_path / "report.md").read_text()  # what it covers is in the report; what it leaves out is not
    assert "walker/sprl: 0/4 seeds" in doc and "outside --methods" not in doc and "outside --seeds" not in doc

    # so a run that lands outside --methods or --seeds leaves a committed report as it is (CI's --check passes)
    flags = ["--methods", "reparam,reparam-r,sprl", "--seeds", "1-4", "--no-figures", "--bootstrap", "200"]
    assert report.main([str(root), "--out", str(tmp_path), *flags]) == 0
    write_run(root / "elsewhere", "manual", 1, 0.0, 70.0)
    write_run(root / "elsewhere", "reparam", 9, 0.0, 80.0)
    capsys.readouterr()
    assert report.main([str(root), "--out", str(tmp_path), *flags, "--check"]) == 0, capsys.readouterr().err
    err = capsys.readouterr().err
    assert "outside --methods: manual, vanilla" in err and "outside --seeds: [9]" in err


def test_report_readme_block_and_check(synthetic, tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text("# Title\n\n<!-- report:paper_walker -->\nold table\n<!-- /report:paper_walker -->\n\nrest\n")
    out, args = tmp_path / "out", ["--bootstrap", "500", "--no-figures", "--readme", str(readme)]
    assert report.main([str(synthetic), "--out", str(out), *args]) == 0
    text = readme.read_text()
    table = (out / "paper_walker.md").read_text()
    assert text == f"# Title\n\n<!-- report:paper_walker -->\n{table.rstrip()}\n<!-- /report:paper_walker -->\n\nrest\n"
    assert report.main([str(synthetic), "--out", str(out), *args, "--check"]) == 0
    assert "match the results.json files" in capsys.readouterr().out
    assert report.main([str(synthetic), "--out", str(out), *args]) == 0 and readme.read_text() == text  # idempotent

    # --check names every stale file and writes nothing
    (out / "table_walker.md").write_text("edited by hand\n")
    (out / "per_seed_walker.tex").unlink()
    (out / "old_walker.md").write_text("from an older report\n")
    readme.write_text(text.replace("| Reparam", "| Edited", 1))
    assert report.main([str(synthetic), "--out", str(out), *args, "--check"]) == 1
    err = capsys.readouterr().err
    assert f"{out / 'table_walker.md'}: differs" in err and f"{out / 'per_seed_walker.tex'}: missing" in err
    assert f"{out / 'old_walker.md'}: not made by the report" in err
    assert f"{readme}: a report block differs" in err
    assert (out / "table_walker.md").read_text() == "edited by hand\n" and not (out / "per_seed_walker.tex").exists()

    # a README without a block (of this report's envs), or with a block naming no table, is an error, not a no-op
    for text in ("no block\n", "<!-- report:paper_carracing -->\nkept\n<!-- /report:paper_carracing -->\n"):
        readme.write_text(text)
        assert report.main([str(synthetic), "--out", str(out), *args]) == 1
        assert "/report:NAME --> block of this report's envs (walker)" in capsys.readouterr().err
        assert readme.read_text() == text
    # the block of an env this report does not cover is another report's: left as it is, beside the filled ones,
    # even where an older report left that env's tables in --out
    other = "<!-- report:paper_carracing -->\nthe CarRacing report's table\n<!-- /report:paper_carracing -->\n"
    (out / "paper_carracing.md").write_text("a stale table\n")
    readme.write_text(other + "\n<!-- report:paper_walker -->\n<!-- /report:paper_walker -->\n")
    assert report.main([str(synthetic), "--out", str(out), *args]) == 0
    assert readme.read_text() == other + f"\n<!-- report:paper_walker -->\n{table.rstrip()}\n<!-- /report:paper_walker -->\n"
    (out / "old_walker.md").unlink()
    (out / "paper_carracing.md").unlink()
    assert report.main([str(synthetic), "--out", str(out), *args, "--check"]) == 0, capsys.readouterr().err
    readme.write_text("<!-- report:table_nope -->\n<!-- /report:table_nope -->\n")
    assert report.main([str(synthetic), "--out", str(out), *args]) == 1
    assert "block report:table_nope names no table" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        report.main([str(synthetic), "--out", str(tmp_path / "none"), "--check"])
    assert e.value.code == 2 and "nothing to check" in capsys.readouterr().err


def test_report_check_compares_figures_by_pixels(tmp_path):
    from PIL import Image

    Image.new("RGB", (4, 3), (10, 20, 30)).save(tmp_path / "a.png")
    Image.new("RGB", (4, 3), (10, 20, 30)).save(tmp_path / "b.png", pnginfo=_info("Software", "other"))
    Image.new("RGB", (4, 3), (10, 20, 31)).save(tmp_path / "c.png")
    assert (tmp_path / "a.png").read_bytes() != (tmp_path / "b.png").read_bytes()
    assert report._same(tmp_path / "a.png", tmp_path / "b.png")
    assert not report._same(tmp_path / "a.png", tmp_path / "c.png")


def _info(key, value):
    from PIL import PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text(key, value)
    return info


def test_returns_by_param_bins():
    # walker f in [2, 3] in thirds; the top of the range belongs to the last bin, an edge to the bin above it
    edge = 2.0 + 1.0 / 3.0
    ep = lambda ret, f, rho: {"return": ret, "params": [f, rho, 0.0]}  # noqa: E731
    seed_a = {"test_episodes": [ep(10.0, 2.0, 0.0), ep(20.0, edge, 0.0), ep(30.0, 3.0, 0.2), ep(50.0, 2.9, 0.2)]}
    seed_b = {"test_episodes": [ep(100.0, 2.1, 0.1)]}
    got = report.returns_by_param("walker", [seed_a, seed_b])
    assert [(n, round(lo, 4)) for _, n, lo, _, _ in report.param_bins("walker")][:4] == [
        ("f", 2.0),
        ("f", 2.3333),
        ("f", 2.6667),
        ("rho", 0.0),
    ]
    f_bins, rho_bins, s_bins = got[0:3], got[3:6], got[6:9]
    assert f_bins[0] == pytest.approx((10.0 + 100.0) / 2)  # mean over seeds of the per-seed means
    assert f_bins[1] == 20.0 and f_bins[2] == 40.0  # only seed a has episodes there
    assert rho_bins == [pytest.approx(15.0), 100.0, 40.0]
    assert s_bins[0] == pytest.approx((27.5 + 100.0) / 2) and all(math.isnan(v) for v in s_bins[1:])


def test_moving_average_is_trailing():
    y = np.array([1.0, 5.0, 3.0, 9.0, 0.0, 4.0])
    naive = [np.mean(y[max(0, i - 2) : i + 1]) for i in range(y.size)]  # the point and the 2 before it
    assert report._moving_average(y, 3) == pytest.approx(naive)
    assert report._moving_average(y, 1) == pytest.approx(y)


def test_report_carracing(tmp_path):
    # the headline pair: Reparam-M and Vanilla, one seed each, with CarRacing's metrics and curriculum keys
    def run(method, rets, bounds):
        records = [
            {
                "return": r,
                "length": 1000,
                "params": [(0.31, 0.5, 0.6, 0.71)[k], (0.05, 0.13)[k % 2]],
                "seed": k,
                "collisions": k,
                "obstacles_encountered": 4,
                "tiles_visited": 200 + k,
                "tiles_total": 250,
                "grass_ratio": 0.1 * k,
            }
            for k, r in enumerate(rets)
        ]
        envs.write_results(
            tmp_path / "runs" / f"carracing__{method}__3" / "results.json",
            args={"total_timesteps": 2000, "seed": 3},
            env="carracing",
            method=method,
            seed=3,
            train_time_s=7200.0,
            eval_curve=[(1000, 100.0, 5.0), (2000, 300.0, 5.0)],
            curriculum_curve=[(st, {"upper_kappa": k, "upper_p": q}) for st, k, q in bounds],
            best_step=2000,
            test=envs.aggregate(records, "carracing"),
            test_episodes=records,
            commit="synthet",
        )

    run("reparam-m", [700.0, 600.0, 500.0, 400.0], [(1000, 0.32, 0.051), (2000, 0.40, 0.07)])
    run("vanilla", [600.0, 300.0, 200.0, 100.0], [(1000, 0.31, 0.05), (2000, 0.31, 0.05)])
    out = tmp_path / "out"
    summary = run_report(tmp_path / "runs", out, "--methods", "reparam-m,vanilla", "--seeds", "3")
    rows = {r["method"]: r for r in summary["envs"]["carracing"]["rows"]}
    assert rows["reparam-m"]["mean"] == 550.0 and rows["vanilla"]["mean"] == 300.0
    assert rows["reparam-m"]["metrics"]["collisions"] == 1.5 and rows["reparam-m"]["metrics"]["collision_ratio"] == 6 / 16
    # kappa thirds [0.31, 0.443), [0.443, 0.577), [0.577, 0.71]: episode 0 | 1 | 2, 3 (the top included); p: 0, 2 | - | 1, 3
    assert rows["vanilla"]["by_param"][:3] == [600.0, 300.0, 150.0]
    assert rows["vanilla"]["by_param"][3] == 400.0 and rows["vanilla"]["by_param"][4] is None  # NaN in summary.json
    assert rows["vanilla"]["by_param"][5] == 200.0
    assert md_row(out / "paper_carracing.md", "Reparam-M")[1] == f"550 ± {np.std([700, 600, 500, 400]):.0f} / 650 ± 134"
    assert md_row(out / "paper_carracing.md", "Vanilla")[-1].startswith("2.00 / 3.8")  # hours, as the paper gives them
    assert "*ablations*" not in (out / "paper_carracing.md").read_text()  # Reparam-M is one of table 1's methods
    assert "walker" not in (out / "paper_carracing.md").read_text().lower()  # its caption speaks of CarRacing's columns
    assert md_row(out / "by_param_carracing.md", "Reparam-M")[1:4] == ["700.0", "600.0", "450.0"]
    grid = report.load_runs(tmp_path / "runs", [])
    assert report.curriculum_keys("carracing", summary["envs"]["carracing"], grid) == {"reparam-m": ["upper_"]}
    assert (out / "curriculum_carracing.png").stat().st_size > 1000


def test_report_rows_follow_each_papers_table():
    # Table 1 (CarRacing) has Reparam-M among the methods and Reparam as an ablation; table 2 (walker) the reverse
    assert report.method_order("carracing", report.METHODS)[-3:] == ["reparam-m", "reparam", "reparam-a"]
    assert report.method_order("walker", report.METHODS)[-3:] == ["reparam", "reparam-m", "reparam-a"]
    assert report.method_order("carracing", ["reparam-a", "vanilla", "mine"]) == ["vanilla", "reparam-a", "mine"]
    rows = [{"method": m} for m in ("vanilla", "reparam-m", "reparam", "reparam-a")]
    assert report.first_ablation("carracing", {"rows": rows}) == 2
    assert report.first_ablation("walker", {"rows": rows}) == 1


def test_bootstrap_matches_iqm():
    rng = np.random.default_rng(1)
    seeds = [rng.normal(m, 5.0, size=40) for m in (0.0, 3.0, 6.0)]
    point, low, high = report.bootstrap_iqm(seeds, n_boot=300, rng=np.random.default_rng(0))
    assert point == pytest.approx(np.mean([envs.iqm(x) for x in seeds]))
    assert low < point < high
    again = report.bootstrap_iqm(seeds, n_boot=300, rng=np.random.default_rng(0))
    assert again == (point, low, high)  # a fixed generator seed: the same interval
    assert report._iqm_rows(np.stack(seeds))[1] == pytest.approx(envs.iqm(seeds[1]))


def test_bootstrap_difference_and_ordering():
    rng = np.random.default_rng(2)
    a = [rng.normal(m, 5.0, size=50) for m in (10.0, 12.0)]
    b = [rng.normal(m, 5.0, size=50) for m in (0.0, 1.0, 2.0)]
    diff, low, high = report.bootstrap_difference(a, b, n_boot=400, rng=np.random.default_rng(0))
    assert diff == pytest.approx(np.mean([x.mean() for x in a]) - np.mean([x.mean() for x in b]))
    assert 0 < low < diff < high  # clearly apart: the interval excludes 0
    same, low, high = report.bootstrap_difference(b, b, n_boot=400, rng=np.random.default_rng(0))
    assert same == 0.0 and low < 0 < high
    assert report.ordering(1.0, 2.0, 5.0) == "holds" and report.ordering(-2.0, -1.0, -5.0) == "holds"
    assert report.ordering(1.0, 2.0, -5.0) == "reversed" and report.ordering(-1.0, 2.0, 5.0) == "within noise"
    assert report.ordering(1.0, 2.0, None) == "ours higher"
    assert [report.signed(v) for v in (-0.4, 0.3, 2.6, -12.5)] == ["0", "0", "+3", "-12"]
    assert report.paper_best("walker", ["vanilla", "random", "reparam"]) == "reparam"
    assert report.paper_best("carracing", report.PAPER["carracing"]) == "reparam-m"
    with pytest.raises(ValueError, match="at least one seed"):
        report.bootstrap_difference([], b)


def test_report_orderings_table(synthetic, tmp_path):
    summary = run_report(synthetic, tmp_path, "--no-figures")
    comp = summary["envs"]["walker"]["comparisons"]
    assert list(comp) == ["reparam", "vanilla"]  # the paper's best walker method, then Vanilla
    van = comp["reparam"]["vanilla"]  # Vanilla's reward -151.25 minus Reparam's 153.75; the paper: 90 - 127
    assert van["diff"] == pytest.approx(-305.0) and van["paper"] == -37
    assert van["ordering"] == "holds" and van["paper_in_ci"] is False and van["high"] < 0
    assert comp["vanilla"]["reparam"]["diff"] == pytest.approx(305.0)
    assert md_row(tmp_path / "orderings_walker.md", "Vanilla (2/3 seeds)")[2:9] == ["-37", "holds", "no", "—", "—", "—", "—"]
    cells = md_row(tmp_path / "orderings_walker.md", "Reparam")
    assert cells[1:5] == ["—"] * 4 and cells[5].startswith("+305 [") and cells[6:9] == ["+37", "holds", "no"]


def test_paired_bootstrap_removes_the_seed_effect():
    """Two methods that share each seed's luck (seed means 0, 40, 80) and differ by +5 on every seed: the paired
    CI excludes 0, the unpaired one (seeds resampled independently) does not."""
    rng = np.random.default_rng(3)
    luck = (0.0, 40.0, 80.0, 20.0, 60.0)
    a = [rng.normal(m + 5.0, 5.0, size=200) for m in luck]
    b = [rng.normal(m, 5.0, size=200) for m in luck]
    diff, low, high = report.bootstrap_paired_difference(a, b, n_boot=500, rng=np.random.default_rng(0))
    assert diff == pytest.approx(np.mean([x.mean() - y.mean() for x, y in zip(a, b)]))
    assert 0 < low < diff < high and high - low < 3.0
    _, ulow, uhigh = report.bootstrap_difference(a, b, n_boot=500, rng=np.random.default_rng(0))
    assert ulow < 0 < uhigh and uhigh - ulow > 10 * (high - low)
    with pytest.raises(ValueError, match="the same seeds of both methods"):
        report.bootstrap_paired_difference(a, b[:4])


def test_report_paired_table_uses_the_seeds_both_ran(tmp_path):
    """Reparam on seeds 1-4, Random on 2-5: compared on seeds 2-4 only; Vanilla on two seeds: too few, no cell."""
    for seed in (1, 2, 3, 4):
        write_run(tmp_path / "runs", "reparam", seed, 10.0 * seed, 60.0)
    for seed in (2, 3, 4, 5):
        write_run(tmp_path / "runs", "random", seed, 10.0 * seed - 4.0, 60.0, upper=False)
    for seed in (1, 2):
        write_run(tmp_path / "runs", "vanilla", seed, 0.0, 60.0, upper=False)
    s = run_report(tmp_path / "runs", tmp_path / "out", "--no-figures")["envs"]["walker"]
    c = s["paired"]["random"]["reparam"]
    assert c["seeds"] == [2, 3, 4] and c["diff"] == pytest.approx(4.0) and c["wins"] == 3
    assert "reparam" not in s["paired"]["vanilla"] and "random" not in s["paired"]["vanilla"]
    cells = md_row(tmp_path / "out" / "paired_walker.md", "Reparam (4/5 seeds)")
    assert cells[1:3] == ["—", "—"] and cells[3].startswith("+4 [") and cells[4] == "3/3"


def test_report_pairs_a_method_with_the_reference_that_has_its_options(tmp_path):
    """Reparam (normalized, box penalty, psi in [0, 1]) is paired with Vanilla with the same two options (shift 3
    below it), not with plain Vanilla (shift 50 below); the bound rule is Reparam's own and is not asked of Vanilla.
    Plain Reparam still pairs with plain Vanilla, and a row whose options no reference has gets no cell."""
    options = {"bound_rule": "normalized", "box_coef": 1.0, "psi_input": "unit"}
    for seed in (1, 2, 3):
        write_run(tmp_path / "runs" / "a", "reparam", seed, 10.0 * seed, 60.0, **options)
        write_run(
            tmp_path / "runs" / "b", "vanilla", seed, 10.0 * seed - 3.0, 60.0, upper=False, box_coef=1.0, psi_input="unit"
        )
        write_run(tmp_path / "runs" / "c", "vanilla", seed, 10.0 * seed - 50.0, 60.0, upper=False)
        write_run(tmp_path / "runs" / "d", "reparam", seed, 10.0 * seed - 40.0, 60.0)
        write_run(tmp_path / "runs" / "e", "reparam", seed, 10.0 * seed - 20.0, 60.0, box_coef=1.0)
    assert report.matching_reference("reparam-m+normalized+pull+box+unitpsi", "vanilla") == "vanilla+box+unitpsi"
    s = run_report(tmp_path / "runs", tmp_path / "out", "--no-figures")["envs"]["walker"]
    c = s["paired"]["vanilla"]["reparam+normalized+box+unitpsi"]
    assert c["reference"] == "vanilla+box+unitpsi" and c["diff"] == pytest.approx(3.0) and c["wins"] == 3
    plain = s["paired"]["vanilla"]["reparam"]
    assert "reference" not in plain and plain["diff"] == pytest.approx(10.0)
    assert "reparam+box" not in s["paired"]["vanilla"] and "vanilla+box+unitpsi" not in s["paired"]["vanilla"]
    assert "random" not in s["paired"]
    text = (tmp_path / "out" / "paired_walker.md").read_text()
    assert "paired with the reference that has the same options (Vanilla (box penalty, psi input in [0, 1]))" in text
    cells = md_row(tmp_path / "out" / "paired_walker.md", "Reparam (normalized, box penalty, psi input in [0, 1])")
    assert cells[1].startswith("+3 [") and cells[2] == "3/3"
    assert md_row(tmp_path / "out" / "paired_walker.md", "Reparam (box penalty)")[1:] == ["—", "—"]
    # the variants table: with neither Reparam (normalized, box penalty) nor Reparam (normalized) in the report,
    # the three-option variant is read against plain Reparam (shift 40 below), and the caption says so
    assert report.nearest_parent("reparam+box+unitpsi", ["reparam", "reparam+box"]) == "reparam+box"
    assert report.nearest_parent("reparam+box+unitpsi", ["reparam"]) == "reparam"
    assert report.nearest_parent("reparam", ["reparam"]) is None
    v = s["variants"]["reparam+normalized+box+unitpsi"]
    assert v["parent"] == "reparam" and v["diff"] == pytest.approx(40.0) and v["wins"] == 3
    assert s["variants"]["reparam+box"]["parent"] == "reparam" and s["variants"]["reparam+box"]["diff"] == pytest.approx(20.0)
    assert "the nearest one, by its last options" in (tmp_path / "out" / "variants_walker.md").read_text()


def test_report_selection_table(synthetic, tmp_path):
    # best.pt chosen at the middle evaluation: its E_eval score is that evaluation's, the last one is the final's
    run = {"eval_curve": [[10_000, 5.0, 1.0], [20_000, 90.0, 1.0], [30_000, 40.0, 1.0]], "best_step": 20_000}
    assert report.selection(run) == (20.0, 90.0, 40.0)
    best, at_best, last = report.selection({"eval_curve": [], "best_step": None})
    assert math.isnan(best) and math.isnan(at_best) and math.isnan(last)
    # synthetic Reparam: best.pt at 3k steps scoring shift + 30 (mean 40 over the shifts 0, 10, 20); test 153.75
    summary = run_report(synthetic, tmp_path, "--no-figures")
    row = next(r for r in summary["envs"]["walker"]["rows"] if r["method"] == "reparam")
    assert row["selection"] == {"best_step_k": 3.0, "eval_best": 40.0, "eval_last": 40.0}
    assert md_row(tmp_path / "selection_walker.md", "Reparam")[1:] == ["3", "40.0", "153.8", "-113.8", "40.0"]


def test_report_runs_table_shows_a_collapse_that_best_pt_hides(synthetic, tmp_path):
    """A run that peaks at 300k and falls apart: its late median takes only the last 100k steps' evaluations."""
    curve = [[k * 100_000, float(m), 1.0] for k, m in enumerate([0, 100, 500, 400, 300, 50, 40, 30, 20, 10, -10], 0)]
    assert report.late_median({"eval_curve": curve}) == -10.0  # only 1M's: 900k is not inside the last 100k steps
    fine = [[s * 10_000, 200.0 + s, 1.0] for s in range(1, 101)]
    assert report.late_median({"eval_curve": fine}) == pytest.approx(295.5)  # 291..300: the last 10 of 10k-spaced ones
    assert math.isnan(report.late_median({"eval_curve": []}))
    summary = run_report(synthetic, tmp_path, "--no-figures")
    per_seed = next(r for r in summary["envs"]["walker"]["rows"] if r["method"] == "reparam")["per_seed"]
    assert per_seed["2"]["eval_late_median"] == 30.0 and per_seed["2"]["best_step_k"] == 3.0  # 20, 30, 40 at 1k-3k
    cells = md_row(tmp_path / "runs_walker.md", "Reparam")  # the first of its three rows: seed 1
    assert cells[1] == "1" and cells[3:6] == ["3", "30.0", "20.0"] and cells[6].startswith(f"{per_seed['1']['mean']:.1f} ± ")
    rows = [line for line in (tmp_path / "runs_walker.md").read_text().splitlines() if line.startswith("| ")]
    assert [r.split("|")[2].strip() for r in rows[1:]] == ["1", "2", "1", "2", "3"]  # the paper's order: Vanilla first


def test_report_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        report.main([str(tmp_path), "--out", str(tmp_path / "o"), "--methods", "reparam,nope"])
    assert e.value.code == 2 and "unknown method(s) ['nope']" in capsys.readouterr().err
    assert report.main([str(tmp_path), "--out", str(tmp_path / "o")]) == 1  # no results.json at all
    assert "no usable results.json" in capsys.readouterr().err


def test_report_and_sweep_agree_on_methods():
    assert list(report.LABELS) == list(sweep.METHODS)


# -- sweep ------------------------------------------------------------------------------------------------------
TINY = ["--total-timesteps", "1000", "--", "--eval-freq", "1000", "--eval-episodes", "1", "--test-episodes", "1"]
TINY += ["--max-episode-steps", "50"]


@pytest.fixture
def sweep_env(monkeypatch):
    for key, value in ENV.items():
        monkeypatch.setenv(key, value)


def test_sweep_runs_skips_and_resumes(tmp_path, capsys, sweep_env):
    grid = ["--env", "walker", "--methods", "vanilla,reparam-m", "--seeds", "1-2", "--workers", "2"]
    base = [*grid, "--runs-dir", str(tmp_path)]
    assert sweep.main([*base, *TINY]) == 0
    out = capsys.readouterr().out
    for method in ("vanilla", "reparam-m"):
        for seed in (1, 2):
            run = tmp_path / f"walker__{method}__{seed}"
            results = envs.read_results(run / "results.json")
            assert results["method"] == method and results["seed"] == seed
            assert results["args"]["eval_episodes"] == 1  # the flags after `--` reached the script
            if method == "reparam-m":
                assert results["args"]["beta"] == 1.0  # and the method's own flags
            assert "test on 1 E_test episodes" in (run / "train.log").read_text()
    assert out.count(": done") == 4

    # a second call skips everything; runs killed after their checkpoint (last.pt, no results.json) are resumed,
    # a baseline (which serves both envs) with its --env given again
    for name in ("walker__reparam-m__2", "walker__vanilla__1"):
        (tmp_path / name / "results.json").unlink()
    # a resumed run keeps its own total steps even where this sweep's --total-timesteps differs
    longer = ["--total-timesteps", "3000", *TINY[2:]]
    assert sweep.main([*base, "--dry-run", *longer]) == 0
    dry = capsys.readouterr().out
    assert "2 done" in dry and f"--resume {tmp_path / 'walker__reparam-m__2' / 'last.pt'}\n" in dry
    assert f"vanilla.py --env walker --resume {tmp_path / 'walker__vanilla__1' / 'last.pt'}\n" in dry
    assert sweep.main([*base, *longer]) == 0
    out = capsys.readouterr().out
    assert "total: 2 resumed, 2 skipped" in out
    for name in ("walker__reparam-m__2", "walker__vanilla__1"):
        assert f"{name}: resumed" in out and "resumed" in (tmp_path / name / "train.log").read_text()
        results = envs.read_results(tmp_path / name / "results.json")
        assert results["args"]["total_timesteps"] == 1000 and results["curriculum_curve"][-1][0] == 1000


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_ctrl_c_of_a_local_sweep_leaves_every_run_a_fresh_last_pt(tmp_path, how):
    """A terminal's Ctrl-C goes to its whole foreground process group. The trainers must get one SIGINT (the sweep's),
    finish their update, write last.pt and stop; a second SIGINT would stop them at once, without last.pt. A SIGTERM
    to the sweep alone (kill, timeout) does the same; the trainers, in sessions of their own, would run on unseen."""
    methods = ["reparam", "vanilla"] if how == "ctrl-c" else ["vanilla"]
    cmd = [sys.executable, str(ROOT / "experiments" / "sweep.py"), "--env", "walker", "--methods", ",".join(methods)]
    cmd += ["--seeds", "0", "--workers", str(len(methods)), "--runs-dir", str(tmp_path), "--total-timesteps", "400000", "--"]
    cmd += ["--eval-freq", "100000", "--eval-episodes", "1", "--test-episodes", "1", "--checkpoint-freq", "1000"]

    def foreground():  # a group of its own and Ctrl-C at its default, as a terminal's foreground job has (a shell's
        os.setsid()  # `cmd &` without job control starts its job with SIGINT ignored, and the pytest run may be one)
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=foreground
    )
    logs = [tmp_path / f"walker__{m}__0" / "train.log" for m in methods]
    deadline = time.time() + 120
    while time.time() < deadline and not all(p.exists() and "step " in p.read_text() for p in logs):
        time.sleep(0.2)  # the trainers are in their loop (the progress line), long before any checkpoint
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)  # what the terminal does
    else:
        proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=300)  # one update and last.pt: seconds when idle, minutes on a loaded VM
    assert proc.returncode == (130 if how == "ctrl-c" else 143), out
    for log in logs:
        text = log.read_text()
        assert "stopped at step" in text and "continue with --resume" in text, text[-2000:]
        ckpt = torch.load(log.parent / "last.pt", weights_only=False)
        assert ckpt["global_step"] > 0 and not (log.parent / "results.json").exists()
    assert f"total: {len(methods)} interrupted" in out


def test_sweep_with_committed_results_redoes_nothing_on_a_fresh_machine(tmp_path, capsys, sweep_env):
    committed = tmp_path / "results" / "walker"
    grid = ["--env", "walker", "--methods", "reparam", "--seeds", "1", "--results", str(committed)]
    assert sweep.main([*grid, "--runs-dir", str(tmp_path / "runs"), *TINY]) == 0
    copied = committed / "walker__reparam__1" / "results.json"
    assert copied.read_bytes() == (tmp_path / "runs" / "walker__reparam__1" / "results.json").read_bytes()
    assert sorted(p.name for p in copied.parent.iterdir()) == ["results.json"]  # no temp file, no checkpoint
    capsys.readouterr()
    assert sweep.main([*grid, "--runs-dir", str(tmp_path / "fresh"), *TINY]) == 0  # a new clone: no run directories
    assert "total: 1 skipped" in capsys.readouterr().out and not (tmp_path / "fresh").exists()


def test_sweep_runs_beside_each_other_let_idle_openmp_threads_sleep(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert "OMP_WAIT_POLICY" not in sweep.Sweep(workers=1).env  # alone on the cores: spinning is faster
    assert sweep.Sweep(workers=2).env["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    assert sweep.Sweep(workers=2).env["OMP_WAIT_POLICY"] == "ACTIVE"  # the user's choice stands


def test_sweep_failure_does_not_stop_the_rest(tmp_path, capsys, monkeypatch, sweep_env):
    failing = tmp_path / "fail.py"
    failing.write_text("import sys\nprint('boom: bad things')\nsys.exit(1)\n")
    monkeypatch.setitem(sweep.METHODS, "reparam-m", (str(failing), ""))
    monkeypatch.setitem(sweep.METHODS, "vanilla", ("baselines/not_written_yet.py", "--env {env}"))
    argv = ["--env", "walker", "--methods", "vanilla,reparam-m,reparam", "--seeds", "1", "--workers", "1"]
    assert sweep.main([*argv, "--runs-dir", str(tmp_path / "runs"), *TINY]) == 1
    captured = capsys.readouterr()
    assert "| boom: bad things" in captured.out  # the tail of the failing run's log
    assert "not_written_yet.py does not exist" in captured.out
    assert "walker__reparam__1: done" in captured.out
    assert "2 run(s) failed" in captured.err
    assert envs.read_results(tmp_path / "runs" / "walker__reparam__1" / "results.json")["method"] == "reparam"
    summary = [line for line in captured.out.splitlines() if line.startswith("walker__")]
    assert [line.split()[1] for line in summary[-3:]] == ["failed", "failed", "done"]


def test_sweep_reports_a_script_stopped_by_its_own_signal_as_interrupted(tmp_path, capsys, monkeypatch, sweep_env):
    """`kill -INT` or `kill` of the trainer itself (not of the sweep): it wrote last.pt and exited 130 or 143. That is
    an interruption the next sweep resumes, not a failure; without last.pt the same exit status is a failure."""
    stopped = tmp_path / "stopped.py"  # what a trainer does on a signal: last.pt in its run directory, 128 + signum
    stopped.write_text(
        "import sys, pathlib\nargs = sys.argv\nrun = pathlib.Path(args[args.index('--runs-dir') + 1]) / "
        "args[args.index('--run-name') + 1]\n(run / 'last.pt').write_bytes(b'x')\n"
        "sys.exit(143 if 'random' in run.name else 130)\n"
    )
    crashed = tmp_path / "crashed.py"  # the same status, no last.pt
    crashed.write_text("import sys\nsys.exit(130)\n")
    monkeypatch.setitem(sweep.METHODS, "vanilla", (str(stopped), ""))
    monkeypatch.setitem(sweep.METHODS, "random", (str(stopped), ""))
    monkeypatch.setitem(sweep.METHODS, "manual", (str(crashed), ""))
    argv = ["--env", "walker", "--methods", "vanilla,random", "--seeds", "1", "--workers", "1"]
    assert sweep.main([*argv, "--runs-dir", str(tmp_path / "runs"), *TINY]) == 1
    captured = capsys.readouterr()
    assert "walker__vanilla__1: interrupted" in captured.out and "stopped by SIGINT from outside the sweep" in captured.out
    assert "stopped by SIGTERM from outside the sweep" in captured.out and "failed" not in captured.out
    assert "2 run(s) stopped from outside the sweep: walker__vanilla__1, walker__random__1" in captured.err
    argv[3] = "manual"
    assert sweep.main([*argv, "--runs-dir", str(tmp_path / "runs"), *TINY]) == 1
    captured = capsys.readouterr()
    assert "walker__manual__1: failed" in captured.out and "1 run(s) failed" in captured.err


def test_sweep_dry_run_and_bad_input(tmp_path, capsys):
    argv = ["--env", "both", "--methods", "all", "--seeds", "1,3", "--runs-dir", str(tmp_path), "--dry-run"]
    assert sweep.main([*argv, "--", "--eval-freq", "5000"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith(sys.executable)]
    assert len(lines) == 2 * 10 * 2
    assert not list(tmp_path.iterdir())  # nothing created
    a = next(line for line in lines if "carracing__reparam-a__3" in line)
    assert "reparam_ppo_carracing.py --bidirectional --beta 1.0 --seed 3 --total-timesteps 1000000" in a
    assert a.endswith("--eval-freq 5000")
    w = next(line for line in lines if "walker__reparam-a__1" in line)
    assert "--bidirectional --seed 1" in w and "--beta" not in w
    assert "baselines/reverse.py --env walker" in next(line for line in lines if "walker__reparam-r__1" in line)
    assert sweep.parse_seeds("1-3,7,2") == [1, 2, 3, 7]
    for bad, message in (
        (["--methods", "reparam,foo"], "unknown method(s) ['foo']"),
        (["--seeds", "5-1"], "empty range"),
        (["--seeds", "x"], "cannot read 'x'"),
        (["--env", "mars"], "--env must be one of"),
        (["--workers", "0"], "--workers must be > 0"),
        (["--", "--seed", "3"], "the sweep sets it"),
    ):
        with pytest.raises(SystemExit) as e:
            sweep.main(["--dry-run", *bad])
        assert e.value.code == 2 and message in capsys.readouterr().err, bad


def test_figures_writes_the_benchmark_grid(tmp_path):
    out = tmp_path / "envs.png"
    run_python([ROOT / "experiments" / "figures.py", "--out", out], timeout=120)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


# -- play ---------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """best.pt of a real 1000-step walker Reparam run."""
    runs = tmp_path_factory.mktemp("play")
    cmd = [ROOT / "reparam_ppo_walker.py", "--total-timesteps", "1000", "--eval-episodes", "1"]
    cmd += [
        "--test-episodes",
        "1",
        "--max-episode-steps",
        "50",
        "--eval-envs",
        "1",
        "--runs-dir",
        str(runs),
        "--run-name",
        "r",
    ]
    run_python(cmd)
    return runs / "r" / "best.pt"


def test_play_prints_every_episode_and_writes_a_gif(tiny_checkpoint, tmp_path, capsys):
    play = load_script(ROOT / "experiments" / "play.py")
    gif = tmp_path / "agent.gif"
    argv = [str(tiny_checkpoint), "--params", "2.9", "0.2", "0.01", "--seed", "7", "--episodes", "2", "--gif", str(gif)]
    assert play.main([*argv, "--max-episode-steps", "120"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "walker, psi = (f=2.9, rho=0.2, s=0.01)"
    assert out[1].startswith("seed 7: return ") and out[2].startswith("seed 8: return ") and "pit_falls" in out[1]
    # the same episodes as the protocol's evaluation of that agent
    agent, name = play.load_agent(str(tiny_checkpoint))
    pairs = [((2.9, 0.2, 0.01), 7), ((2.9, 0.2, 0.01), 8)]
    records = envs.evaluate_agent(agent, name, pairs, num_envs=1, asynchronous=False, max_steps=120)
    assert [f"return {r['return']:.1f} in {r['length']} steps" in line for r, line in zip(records, out[1:3])] == [True, True]
    from PIL import Image

    assert Image.open(gif).n_frames > 5
    strip = tmp_path / "strip.png"
    argv = [str(tiny_checkpoint), "--params", "2.9", "0.2", "0.01", "--strip", str(strip), "--strip-frames", "4"]
    assert play.main([*argv, "--max-episode-steps", "30"]) == 0
    out = capsys.readouterr().out.splitlines()
    length = int(out[1].split(" in ")[1].split()[0])  # "seed 0: return R in L steps (...)": L steps, L + 1 frames
    assert out[-1] == f"strip: {strip} (steps 0, {round(length / 3)}, {round(2 * length / 3)}, {length} of seed 0)"
    image = Image.open(strip)
    frame = envs.protocol.play_episode(agent, name, (np.array([2.9, 0.2, 0.01]), 0), max_steps=1, render_mode="rgb_array")
    w, h = frame[1][0].shape[1] // 2, frame[1][0].shape[0] // 2
    assert image.format == "PNG" and image.size == (4 * w + 3 * 4, h)  # 4 half-size frames, 4-pixel gaps
    assert play.main([str(tiny_checkpoint), "--max-episode-steps", "120", "--actions"]) == 0  # default psi, one episode
    out = capsys.readouterr().out
    assert out.startswith("walker, psi = (f=2.5, rho=0, s=0)\nseed 0: return")
    length = int(out.splitlines()[1].split(" in ")[1].split()[0])
    assert out.splitlines()[-1].startswith(f"actions before the box's clip over {length} steps, per dimension: mean (")
    actions = np.array([[0.5, -3.0], [1.5, 0.0], [0.0, 0.5], [0.5, 0.5]])  # dim 0: one step above 1; dim 1: one below -1
    line = play.describe_actions(actions, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    assert line.endswith("mean (0.62, -0.50), min (0.00, -3.00), max (1.50, 0.50), outside the box (0.25, 0.25)")


def test_play_sampled_and_eval_set(tiny_checkpoint, capsys):
    """--sampled acts with the training policy, reproducibly per --seed; --eval-set plays E_eval's own pairs."""
    play = load_script(ROOT / "experiments" / "play.py")
    argv = [str(tiny_checkpoint), "--params", "2.9", "0.2", "0.01", "--episodes", "2", "--max-episode-steps", "60"]
    outputs = {}
    for extra in ([], ["--sampled"], ["--sampled"], ["--sampled", "--seed", "1"]):
        assert play.main([*argv, *extra, "--actions"]) == 0
        outputs.setdefault(" ".join(extra), []).append(capsys.readouterr().out)
    mean, (sampled, again), other = outputs[""][0], outputs["--sampled"], outputs["--sampled --seed 1"][0]
    assert sampled.splitlines()[0] == "walker, psi = (f=2.9, rho=0.2, s=0.01), the sampled training policy"
    assert sampled == again  # the same noise for the same --seed
    assert sampled.splitlines()[1:] != mean.splitlines()[1:] and sampled.splitlines()[1:] != other.splitlines()[1:]
    assert play.main([str(tiny_checkpoint), "--eval-set", "--max-episode-steps", "5"]) == 0
    out = capsys.readouterr().out.splitlines()
    pairs = envs.eval_set("walker")
    assert out[0] == "walker, E_eval" and len(out) == 1 + len(pairs) + 1 and out[-1].startswith("mean return ")
    for line, (psi, seed) in zip(out[1:], pairs):
        assert line.startswith(f"psi = (f={psi[0]:g}, rho={psi[1]:g}, s={psi[2]:g}), seed {seed}: return "), line


def test_clipped_mean_is_the_mean_of_the_clipped_gaussian(tiny_checkpoint, capsys):
    play = load_script(ROOT / "experiments" / "play.py")
    mu, sigma = torch.tensor([-3.0, -0.7, 0.0, 0.4, 0.9, 5.0]), torch.tensor([0.5, 0.7, 1.0, 0.01, 0.3, 0.2])
    low, high = torch.zeros(6), torch.ones(6)
    samples = (mu + sigma * torch.randn(400_000, 6, generator=torch.Generator().manual_seed(0))).clamp(low, high)
    torch.testing.assert_close(play.clipped_mean(mu, sigma, low, high), samples.mean(0), atol=3e-3, rtol=0)
    got = play.clipped_mean(mu, sigma, low, high)
    assert got[0] < 1e-4 and got[3] == pytest.approx(0.4, abs=1e-6) and got[5] == pytest.approx(1.0, abs=1e-6)
    assert got[1] > 0.05  # a brake mean of -0.7: the mean action never brakes, the executed one does on average
    argv = [str(tiny_checkpoint), "--params", "2.9", "0.2", "0.01", "--max-episode-steps", "30"]
    assert play.main([*argv, "--clipped-mean"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "walker, psi = (f=2.9, rho=0.2, s=0.01), the clipped action's mean"
    assert play.main([*argv, "--clipped-mean", "--sampled"]) == 2
    assert "--sampled and --clipped-mean are two policies: choose one" in capsys.readouterr().err


@pytest.mark.parametrize("agent", ["walker_reparam_seed0.pt", "walker_reparam_normalized_seed2.pt"])
def test_the_committed_walker_agent_plays_as_the_readme_says(capsys, agent):
    """results/pretrained/walker_reparam_*.pt still load into today's agent and walk the easiest course."""
    play = load_script(ROOT / "experiments" / "play.py")
    assert play.main([str(ROOT / "results/pretrained" / agent), "--params", "2.0", "0.0", "0.0"]) == 0
    line = capsys.readouterr().out.splitlines()[1]  # "seed 0: return 250.8 in 1588 steps (failure none, ..." here
    ret, steps = float(line.split()[3]), int(line.split()[5])  # loose bounds: another CPU's floats may differ a little
    assert ret > 200 and 1000 < steps <= 1600 and "(failure none" in line, line


def test_the_committed_carracing_agent_drives(capsys):
    """results/pretrained/carracing_reparam-m_normalized_seed3.pt still loads into today's agent and drives along the easiest
    track (300 steps: the README's 1000-step episodes take too long for a test)."""
    play = load_script(ROOT / "experiments" / "play.py")
    agent = str(ROOT / "results/pretrained/carracing_reparam-m_normalized_seed3.pt")
    assert play.main([agent, "--params", "0.31", "0.05", "--max-episode-steps", "300"]) == 0
    line = capsys.readouterr().out.splitlines()[1]  # "seed 0: return 17.0 in 300 steps (tiles_visited 15, ..." here
    ret, tiles = float(line.split()[3]), int(line.split("tiles_visited ")[1].split(",")[0])
    assert ret > 0 and tiles >= 10, line  # standing still: -30 and no tile; loose bounds for another CPU's floats


def test_play_bad_input_is_one_clear_line(tiny_checkpoint, tmp_path, capsys):
    import torch

    play = load_script(ROOT / "experiments" / "play.py")
    corrupt, foreign, retired = tmp_path / "corrupt.pt", tmp_path / "foreign.pt", tmp_path / "retired.pt"
    corrupt.write_bytes(b"not a checkpoint")
    torch.save({"weights": 1}, foreign)
    best = envs.load_checkpoint(tiny_checkpoint)  # as an earlier version saved a --policy tanh-mean run's best.pt: its
    torch.save({**best, "args": {**best["args"], "policy": "tanh-mean"}}, retired)  # weights fit the Gaussian agent
    for argv, needle in (
        ([str(tmp_path / "missing.pt")], "no checkpoint at"),
        ([str(retired)], f"{retired} was trained with --policy tanh-mean, which this version no longer has"),
        ([str(corrupt)], f"cannot read checkpoint {corrupt}"),
        ([str(foreign)], "is not a checkpoint of a training script"),
        ([str(tiny_checkpoint), "--params", "2.5", "1.5", "0"], "rho=1.5 is outside its valid range [0, 1]"),
        ([str(tiny_checkpoint), "--params", "2.5"], "must have length 3"),
        ([str(tiny_checkpoint), "--episodes", "0"], "--episodes must be >= 1"),
        ([str(tiny_checkpoint), "--max-episode-steps", "0"], "--max-episode-steps must be >= 1"),
        ([str(tiny_checkpoint), "--eval-set", "--params", "2.5", "0", "0"], "--eval-set runs E_eval's own psi and seeds"),
        ([str(tiny_checkpoint), "--eval-set", "--seed", "3"], "drop --params, --episodes and --seed"),
    ):
        assert play.main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, (argv, err)


# -- update_probe -------------------------------------------------------------------------------------------------
def probe_setup(checkpoint, steps):
    probe = load_script(ROOT / "experiments" / "update_probe.py")
    agent, name, module, args, _ = probe.load_run(str(checkpoint))
    space = envs.param_space(name)
    batch, _ = probe.rollout(agent, name, space.default, steps, 0, args.gamma, args.gae_lambda, module.compute_gae)
    return probe, agent, args, batch


def test_update_probe_moves_the_policy_only_through_what_each_term_reaches(tiny_checkpoint):
    import torch

    probe, agent, args, batch = probe_setup(tiny_checkpoint, 32)
    assert len(batch["x"]) == 32 and torch.allclose(batch["returns"], batch["advantages"] + batch["values"])
    old = probe.policy(agent, batch)
    kl = {}
    for term, lr in (("full", 0.0), ("full", 1e-5), ("full", 1e-3), ("value", 1e-3)):
        new = probe.update(agent, None, batch, args, term, lr, 2, 0, lambda epoch, new: None)
        kl[term, lr] = float(torch.distributions.kl_divergence(old, probe.policy(new, batch)).sum(1).mean())
        if term == "value":  # the walker's actor and critic are separate networks: the value term cannot move the policy
            assert all(torch.equal(a, b) for a, b in zip(agent.actor_mean.parameters(), new.actor_mean.parameters()))
            assert not all(torch.equal(a, b) for a, b in zip(agent.critic.parameters(), new.critic.parameters()))
    assert kl["full", 0.0] == 0.0 and kl["value", 1e-3] == 0.0
    assert 0 < kl["full", 1e-5] < kl["full", 1e-3]
    assert probe.shared_grad_norms(agent, batch, torch.arange(8), args)[2] == 0


def test_update_probe_value_term_moves_a_policy_that_shares_the_cnn():
    import torch

    probe, agent, args, batch = probe_setup(ROOT / "results/pretrained/carracing_reparam-m_normalized_seed3.pt", 32)
    g_pg, g_v, n_shared = probe.shared_grad_norms(agent, batch, torch.arange(8), args)
    assert n_shared == 12 and g_pg > 0 and g_v > 0  # weights and biases of the CNN's 4 layers and the psi MLP's 2
    new = probe.update(agent, None, batch, args, "value", 1e-4, 1, 0, lambda epoch, new: None)
    assert torch.equal(new.actor_logstd, agent.actor_logstd)  # no gradient reaches log std from the value term
    assert float(torch.distributions.kl_divergence(probe.policy(agent, batch), probe.policy(new, batch)).sum(1).mean()) > 0


def test_update_probe_clips_the_value_loss_only_where_asked(tiny_checkpoint, capsys):
    import copy

    import torch

    probe, agent, args, batch = probe_setup(tiny_checkpoint, 32)
    idx = torch.arange(16)
    clipped = copy.copy(args)
    clipped.clip_vloss = True
    with torch.no_grad():
        _, plain = probe.loss_terms(agent, batch, idx, args)
        _, same = probe.loss_terms(agent, batch, idx, clipped)
    assert torch.allclose(plain, same)  # the agent has not moved from the rollout's values: nothing to clip
    # as if each value had moved by 1 towards its return since the rollout: the clipped loss counts a move of 0.2
    toward = torch.sign(batch["returns"] - batch["values"])
    moved = dict(batch, values=batch["values"] - toward)
    with torch.no_grad():
        _, bound = probe.loss_terms(agent, moved, idx, clipped)
        new = agent.get_value(batch["x"][idx], batch["psi"][idx]).view(-1)
    old, ret = moved["values"][idx], batch["returns"][idx]
    expected = ((old + args.clip_coef * toward[idx] - ret) ** 2).mean() * args.vf_coef
    assert torch.allclose(bound, expected) and float(bound) > float(plain) > 0
    assert torch.allclose(plain, ((new - ret) ** 2).mean() * args.vf_coef)
    assert probe.main([str(tiny_checkpoint), "--steps", "32", "--epochs", "1", "--terms", "value", "--clip-vloss", "on"]) == 0
    assert "value loss clipped at +-0.2" in capsys.readouterr().out
    assert probe.main([str(tiny_checkpoint), "--steps", "32", "--epochs", "1", "--terms", "value"]) == 0
    assert "value loss unclipped" in capsys.readouterr().out


def test_update_probe_prints_and_refuses_bad_input(tiny_checkpoint, capsys):
    probe = load_script(ROOT / "experiments" / "update_probe.py")
    assert probe.main([str(tiny_checkpoint), "--steps", "32", "--epochs", "2", "--lr", "0", "--terms", "full"]) == 0
    out = capsys.readouterr().out
    assert "32 steps" in out and "Adam fresh" in out and "on the 0 parameter tensors" in out
    assert "lr 0, full: KL(old || new) mean (median) after each epoch: 0.0000 (0.0000), 0.0000 (0.0000)" in out
    for argv, needle in (
        ([str(tiny_checkpoint), "--terms", "both"], "--terms: unknown both"),
        ([str(tiny_checkpoint), "--steps", "3"], "--steps must be >= the run's 16 minibatches, got 3"),
        ([str(tiny_checkpoint), "--epochs", "0"], "--epochs must be >= 1"),
        ([str(tiny_checkpoint), "--params", "2.5", "1.5", "0"], "rho=1.5 is outside its valid range"),
        (["missing.pt"], "no checkpoint at missing.pt"),
    ):
        assert probe.main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, (argv, err)


# -- bench_eval ---------------------------------------------------------------------------------------------------
def test_bench_eval_times_each_layout_on_the_same_records(tiny_checkpoint, tmp_path, capsys, monkeypatch):
    flags = ["--env", "walker", "--repeats", "2", "--checkpoint", str(tiny_checkpoint), "--episodes", "3"]
    flags += ["--num-envs", "2", "--layouts", "1", "2"]
    out = run_python([ROOT / "experiments" / "bench_eval.py", *flags]).stdout
    lines = out.splitlines()
    assert lines[0] == "walker: 3 E_eval episodes on 2 sub-envs, torch threads 1"
    rounds = [line for line in lines if line.startswith("round ")]
    assert [r.split(":")[0] for r in rounds] == [f"round {r}, processes {k}" for r in (1, 2) for k in (1, 2)]
    assert len({r.split("inference), ")[1] for r in rounds}) == 1  # the same episodes (steps) in every layout
    assert lines[-2].startswith("processes 1: ") and lines[-1].startswith("processes 2: ") and "inference" in lines[-1]
    for bad, needle in (
        (["--layouts", "0"], "--layouts must be >= 1"),
        (["--episodes", "11"], "--episodes must be <= 10, the size of E_eval"),
        (["--layouts", "1", "3"], "--layouts: at most one process per sub-env, here 2"),
        (["--checkpoint", str(ROOT / "README.md")], "--checkpoint"),
    ):  # in this process: argparse's error is the exit and its one line
        bench, threads = load_script(ROOT / "experiments" / "bench_eval.py"), torch.get_num_threads()
        with pytest.raises(SystemExit) as exit_info:
            bench.main([*flags, *bad])
        torch.set_num_threads(threads)  # bench_eval sets the script's before some of its checks
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and needle in err.splitlines()[-1], err

    # a checkpoint trained with --psi-input unit is rebuilt as its run built it: the same weights, another input
    unit = tmp_path / "unit.pt"
    ckpt = envs.load_checkpoint(tiny_checkpoint)
    envs.save_atomic({**ckpt, "args": {**ckpt["args"], "psi_input": "unit"}}, unit)
    built, script_agent = [], envs.script_agent
    monkeypatch.setattr(envs, "script_agent", lambda *a: built.append(script_agent(*a)) or built[-1])
    for path in (tiny_checkpoint, unit):
        bench, threads = load_script(ROOT / "experiments" / "bench_eval.py"), torch.get_num_threads()
        bench.main(["--env", "walker", "--checkpoint", str(path), "--episodes", "1", "--num-envs", "1", "--layouts", "1"])
        torch.set_num_threads(threads)
    assert [agent.psi_low is None for agent in built] == [True, False]


# -- psi_probe ----------------------------------------------------------------------------------------------------
def test_psi_probe_shows_the_policy_a_clipped_psi_and_leaves_the_env_alone(tiny_checkpoint, tmp_path, capsys):
    import torch

    probe = load_script(ROOT / "experiments" / "psi_probe.py")
    seen = []

    class Recorder:  # an agent that records the psi it is shown
        def act(self, x, psi):
            seen.append(psi.numpy().copy())
            return torch.zeros((x.shape[0], 4))

    space = envs.param_space("walker")
    policy = probe.probed_policy(Recorder(), "walker", probe.parse_overrides(["f=2.0:2.1"], ["s=0.005"], space))
    obs = {"state": np.zeros((2, 24), np.float32), "params": np.array([[2.9, 0.1, 0.0], [2.05, 0.2, 0.01]], np.float32)}
    policy(obs)
    assert np.allclose(seen[0], [[2.1, 0.1, 0.005], [2.05, 0.2, 0.005]])  # f clipped, s set, rho untouched
    assert obs["params"][0, 0] == np.float32(2.9)  # the caller's observation is not changed

    # a real checkpoint: a clip that holds the whole range changes nothing; a set psi changes the episodes,
    # whose records keep the env's true psi
    results = tiny_checkpoint.parent / "results.json"
    run = [str(tiny_checkpoint), "--episodes", "3", "--max-episode-steps", "50", "--eval-envs", "1"]  # as the run tested
    out = tmp_path / "same.json"
    assert probe.main([*run, "--clip", "f=0:10", "--out", str(out)]) == 0
    same = json.loads(out.read_text())
    assert same["episodes_records"]["as_trained"] == same["episodes_records"]["probed"]
    assert (
        same["git_commit"] == envs.git_commit()
        and same["probe"] == {"f": [0.0, 10.0]}
        and same["summary"]["probed"]["mean"] == same["summary"]["as_trained"]["mean"]
    )
    first = envs.read_results(results)["test_episodes"][0]
    assert same["episodes_records"]["as_trained"][0]["return"] == first["return"]  # the run's own test episode
    out = tmp_path / "set.json"
    assert probe.main([*run, "--set", "f=9.5", "--set", "rho=0.9", "--out", str(out)]) == 0
    probed = json.loads(out.read_text())["episodes_records"]
    assert [r["return"] for r in probed["probed"]] != [r["return"] for r in probed["as_trained"]]
    assert [r["params"] for r in probed["probed"]] == [list(map(float, psi)) for psi, _ in envs.test_set("walker")[:3]]
    text = capsys.readouterr().out
    assert "probed: the policy sees f in [9.5, 9.5], rho in [0.9, 0.9]" in text and "f [2.67, 3]" in text

    # bad input: one clear line each
    for argv, needle in (
        ([str(tiny_checkpoint)], "give at least one --clip NAME=LO:HI or --set NAME=VALUE"),
        ([str(tiny_checkpoint), "--clip", "g=1:2"], "expected NAME=LO:HI with NAME in"),
        ([str(tiny_checkpoint), "--clip", "f=3:2"], "need finite LO <= HI"),
        ([str(tiny_checkpoint), "--clip", "f=2"], "cannot read '2' as LO:HI"),
        ([str(tiny_checkpoint), "--set", "f=2", "--clip", "f=2:3"], "f is already probed"),
        ([str(tiny_checkpoint), "--set", "f=2", "--episodes", "501"], "--episodes must be in [1, 500]"),
        ([*run, "--set", "f=2", "--as-trained-from", str(results)], "its test episodes are not the first 3 E_test pairs"),
    ):
        assert probe.main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, (argv, err)


# -- value_probe --------------------------------------------------------------------------------------------------
def test_value_probe_reads_v_along_each_parameter_and_the_curriculums_gradient(tiny_checkpoint, tmp_path, capsys, monkeypatch):
    probe = load_script(ROOT / "experiments" / "value_probe.py")
    space = envs.param_space("walker")
    low, high = space.low.astype(float), space.high.astype(float)
    w = torch.tensor([1.0, -20.0, 300.0])

    class Linear:  # V(x, psi) = psi . w + x's first feature: known values and gradient
        def get_value(self, x, psi):
            return (psi @ w + x[:, 0]).unsqueeze(-1)

    x = np.array([[0.0, 1.0], [1.0, 0.0], [8.0, 5.0]], dtype=np.float32)  # first features 0, 1, 8: mean 3, median 1
    psi = np.array([2.5, 0.1, 0.005])
    monkeypatch.setattr(probe, "BATCH", 2)  # two batches: the mean is over all of them
    assert probe.mean_value(Linear(), x, psi) == pytest.approx(float(psi @ w.numpy()) + 3.0, rel=1e-6)
    u_t = np.array([0.5, 0.25, 1.0])
    z = np.random.default_rng(0).random((3, 3))  # the probe's own draw for 3 observations
    expected = z.mean(0) * (high - low) * w.numpy()  # d/du mean_i (low + width z_i u) . w
    assert np.allclose(probe.curriculum_gradient(Linear(), x, u_t, low, high), expected, rtol=1e-5)

    # a real checkpoint: the grid's V, its slopes, the bound at the checkpoint's step and the gradient there, which a
    # central difference of the same objective agrees with
    results = tiny_checkpoint.parent / "results.json"
    out = tmp_path / "probe.json"
    argv = [str(tiny_checkpoint), "--results", str(results), "--points", "3", "--episodes", "1", "--max-episode-steps", "40"]
    assert probe.main([*argv, "--at", "rho=0.1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["observations"] == 40 and doc["others"] == [2.0, 0.1, 0.0] and doc["git_commit"] == envs.git_commit()
    f = doc["params"]["f"]
    assert f["u"] == [0.0, 0.5, 1.0] and np.allclose(f["psi"], [2.0, 2.5, 3.0])
    assert doc["V_over_x"]["min"] <= f["V"][0] <= doc["V_over_x"]["max"] and doc["V_over_x"]["std"] > 0
    for name in ("f", "rho", "s"):  # every sweep starts from the same held psi: one parameter's grid does not leak
        assert doc["params"][name]["V"][0 if name != "rho" else 1] == pytest.approx(doc["V_over_x"]["mean"], abs=1e-9)
    assert np.allclose(f["slope_u"], np.diff(f["V"]) / 0.5)
    agent, *_ = load_script(ROOT / "experiments" / "play.py").load_run(str(tiny_checkpoint))
    obs = probe.collect_observations(agent, "walker", 1, 40, 500)
    assert f["V"][1] == pytest.approx(probe.mean_value(agent, obs, np.array([2.5, 0.1, 0.0])), abs=1e-6)
    step = envs.load_checkpoint(tiny_checkpoint)["global_step"]
    record = [rec for s, rec in envs.read_results(results)["curriculum_curve"] if s <= step][-1]
    bound = np.array([record[f"upper_{n}"] for n in space.names])
    assert np.allclose(doc["bound"]["psi_t"], bound) and np.allclose(doc["bound"]["u_t"], (bound - low) / (high - low))
    g, h = np.array(doc["bound"]["g_u"]), 1e-2
    zz = torch.as_tensor(np.random.default_rng(0).random((len(obs), 3)), dtype=torch.float32)

    def objective(u):
        psi_i = torch.as_tensor(low, dtype=torch.float32) + torch.as_tensor(high - low, dtype=torch.float32) * zz * u
        with torch.no_grad():
            return float(agent.get_value(torch.as_tensor(obs), psi_i).mean())

    for j in range(3):
        e = np.eye(3)[j] * h
        central = (
            objective(torch.as_tensor(doc["bound"]["u_t"] + e, dtype=torch.float32))
            - objective(torch.as_tensor(doc["bound"]["u_t"] - e, dtype=torch.float32))
        ) / (2 * h)
        assert g[j] == pytest.approx(central, rel=0.05, abs=1e-4)
    text = capsys.readouterr().out
    assert "others at f=2, rho=0.1, s=0" in text and "the curriculum's gradient there, g_u: f " in text

    # bad input: one clear line each
    for extra, needle in (
        (["--at", "g=1"], "expected NAME=VALUE with NAME in"),
        (["--at", "f=5"], "f must be in [2, 3]"),
        (["--at", "f=x"], "cannot read 'x' as a number"),
        (["--points", "1"], "--points must be >= 2"),
        (["--episodes", "11"], "--episodes must be in [1, 10]"),
        (["--max-obs", "0"], "--max-obs must be >= 1"),
        (["--out", str(tiny_checkpoint / "x.json")], "cannot write there"),  # under a file
        (["--results", str(tiny_checkpoint)], "--results"),  # not JSON
    ):
        assert probe.main([str(tiny_checkpoint), *extra]) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, (extra, err)
    other = tmp_path / "other" / "results.json"
    other.parent.mkdir()
    other.write_text(results.read_text().replace('"env": "walker"', '"env": "carracing"'))
    assert probe.main([str(tiny_checkpoint), "--results", str(other)]) == 2
    assert "a carracing run, the checkpoint is walker's" in capsys.readouterr().err
    other.write_text(results.read_text().replace('"seed": 1,', '"seed": 7,', 1))
    assert probe.main([str(tiny_checkpoint), "--results", str(other)]) == 2
    assert "seed 7, the checkpoint's is 1" in capsys.readouterr().err


def test_sweep_status_reads_the_run_directories(tmp_path, capsys):
    import os

    runs = tmp_path / "runs"
    write_run(runs, "reparam", 1, 0.0, 60.0)  # done
    old = 1e9  # an old log: not running
    for name, lines, last_pt in (
        ("walker__reparam__2", ["step 5000/1000000 | SPS 900 | ..."], True),  # killed: resumable
        ("walker__reparam__3", ["step 3000/1000000 | ...", "reparam_ppo_walker.py: error: non-finite loss"], True),
        ("walker__reparam__4", ["step 7000/1000000 | SPS 800 | ..."], False),  # running: a fresh log
    ):
        (runs / name).mkdir(parents=True)
        (runs / name / "train.log").write_text("\n".join(lines) + "\n")
        if last_pt:
            (runs / name / "last.pt").write_bytes(b"x")
        if name != "walker__reparam__4":
            os.utime(runs / name / "train.log", (old, old))
    argv = ["--env", "walker", "--methods", "reparam", "--seeds", "1-5", "--runs-dir", str(runs), "--status"]
    assert sweep.main(argv) == 0
    rows = {
        line.split()[0]: line.split(None, 2)[1:]
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("walker__")
    }
    assert rows["walker__reparam__1"] == ["done"]
    assert rows["walker__reparam__2"] == ["resumable", "step 5000/1000000"]
    assert rows["walker__reparam__3"][0] == "failed" and "non-finite loss" in rows["walker__reparam__3"][1]
    assert rows["walker__reparam__4"] == ["running", "step 7000/1000000"]
    assert rows["walker__reparam__5"][0] == "not" and rows["walker__reparam__5"][1].strip() == "started"


# -- bench_update ---------------------------------------------------------------------------------------------------
def test_bench_update_counts_the_updates_arithmetic_and_refuses_bad_values(capsys):
    """The walker's update: per sample, each Linear layer's forward and weight gradient cost 2 * in * out FLOPs and
    its input gradient as much again, except the first layers', whose input (the observation) needs none; actor
    27-64-64-4 and critic 27-64-64-1 give 64 896 FLOPs per sample, 1000 samples in 16 minibatches."""
    bench, threads = load_script(ROOT / "experiments" / "bench_update.py"), torch.get_num_threads()
    try:
        bench.main(["--script", "reparam_ppo_walker.py", "--threads", "1", "--rounds", "2", "--updates", "1"])
    finally:
        torch.set_num_threads(threads)
    lines = capsys.readouterr().out.splitlines()
    layers = {"actor": [(27, 64), (64, 64), (64, 4)], "critic": [(27, 64), (64, 64), (64, 1)]}
    per_sample = sum(2 * i * o * (2 if k == 0 else 3) for net in layers.values() for k, (i, o) in enumerate(net))
    assert per_sample == 64896
    assert lines[0].startswith(f"reparam_ppo_walker.py: {per_sample * 1000 / 16 / 1e9:.4g} GFLOP per minibatch step")
    rows = [line.split(" | ") for line in lines[3:]]
    assert [(r[0], r[1]) for r in rows] == [("| 1", "1"), ("| 2", "1")] and all(float(r[3]) > 0 for r in rows)
    for bad, needle in (
        (["--threads", "0"], "--threads must be >= 1"),
        (["--rounds", "0"], "--rounds must be >= 1"),
        (["--script", "no_such.py"], "--script: no such training script: no_such.py"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            bench.main(bad)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and needle in err.splitlines()[-1], err


# -- bench_training -------------------------------------------------------------------------------------------------
def test_bench_training_takes_variants_that_start_with_a_dash():
    """argparse reads a lone "--bf16" as an unknown flag, and the documented fp32-against-bf16 command was refused."""
    split = load_script(ROOT / "experiments" / "bench_training.py").split_variants
    argv = ["--script", "reparam_ppo_carracing.py", "--variants", "", "--bf16", "--bf16 --torch-threads 1", "--repeats", "2"]
    assert split(argv) == (
        ["--script", "reparam_ppo_carracing.py", "--repeats", "2"],
        ["", "--bf16", "--bf16 --torch-threads 1"],
    )
    assert split(["--variants", "--bf16", "--steps=5000"]) == (["--steps=5000"], ["--bf16"])
    assert split(["--steps", "5000", "--torch-threads", "2"]) == (["--steps", "5000", "--torch-threads", "2"], None)
    assert split(["--variants"]) == ([], [])  # main refuses an empty list by name


# -- trace --------------------------------------------------------------------------------------------------------
def test_trace_takes_medians_per_window_and_the_bounds_at_each_windows_end():
    trace = load_script(ROOT / "experiments" / "trace.py")
    steps = range(10_000, 70_000, 10_000)  # windows (0, 30k], (30k, 60k]
    evals = [[s, float(m), 1.0] for s, m in zip(steps, [5, 1, 2, 40, 20, 24])]
    losses = [[s, {"entropy": 4.0 - s / 1e5, "approx_kl": s / 1e6}] for s in steps]
    bounds = [[s, {"upper_f": 2.0 + s / 1e5, "upper_rho": 0.1, "lower_s": 0.01 - s / 1e7}] for s in range(5000, 85_000, 5000)]
    rows = trace.trace("walker", evals, bounds, losses, window=30_000)
    assert [r["steps"] for r in rows] == [(0, 30_000), (30_000, 60_000), (60_000, 90_000)]
    assert (rows[0]["eval_median"], rows[0]["eval_min"], rows[0]["eval_max"], rows[0]["n_eval"]) == (2.0, 1.0, 5.0, 3)
    assert rows[1]["eval_median"] == 24.0 and rows[1]["entropy"] == pytest.approx(3.5) and rows[1]["approx_kl"] == 0.05
    assert rows[0]["upper_f"] == pytest.approx((2.3, 0.3)) and rows[1]["upper_rho"] == pytest.approx((0.1, 0.5))
    assert rows[1]["lower_s"] == pytest.approx((0.004, 0.4))  # a Reverse-style lower bound, in units and in u
    assert rows[2]["n_eval"] == 0 and "eval_median" not in rows[2] and rows[2]["upper_f"][0] == pytest.approx(2.8)
    text = trace.format_rows(rows)
    assert "| 0–30 | 2.0 [1.0, 5.0] (n=3) | 3.8 | 0.02 | 0.007 (u 0.70) | 2.3 (u 0.30) | 0.1 (u 0.50) |" in text
    assert "| 60–90 | — | — | — |" in text
    sprl = [[s, {"mu_f": 2.5, "sigma_f": 0.1}] for s in steps]  # a distribution, no bound: E_eval and losses only
    (row,) = trace.trace("walker", evals[:3], sprl[:3], losses[:3], window=30_000)
    assert row["eval_median"] == 2.0 and not any(k.startswith(("upper_", "lower_")) for k in row)
    assert trace.format_rows([row]).splitlines()[0] == "| steps (k) | E_eval median [min, max] | entropy | approx_kl |"
    boxed = [[s, {**d, "beyond_box": s / 1e5}] for s, d in losses]  # a run with --box-coef's diagnostics
    rows = trace.trace("walker", evals, sprl, boxed, window=30_000)
    assert [r["beyond_box"] for r in rows] == pytest.approx([0.2, 0.5])
    lines = trace.format_rows(rows).splitlines()
    assert lines[0].endswith("| entropy | approx_kl | beyond_box |") and lines[2].endswith("| 0.02 | 0.2 |")
    trained = [[s, {"n": 2, "median": float(m)}] for s, m in zip(steps, [10, 30, 20, 50, 60, 40])] + [[70_000, {"n": 0}]]
    rows = trace.trace("walker", evals, bounds, losses, window=30_000, train_curve=trained)
    assert [r.get("train_median") for r in rows] == [20.0, 50.0, None]  # an interval without episodes: nothing
    lines = trace.format_rows(rows).splitlines()
    assert lines[0].startswith("| steps (k) | E_eval median [min, max] | training return | entropy |")
    assert lines[2].startswith("| 0–30 | 2.0 [1.0, 5.0] (n=3) | 20.0 | 3.8 |") and lines[4].startswith("| 60–90 | — | — |")


def test_trace_reads_a_finished_runs_results_json_and_last_pt_alike(tiny_checkpoint, capsys):
    trace = load_script(ROOT / "experiments" / "trace.py")
    run_dir = tiny_checkpoint.parent
    outs = []
    for name in ("results.json", "last.pt"):
        assert trace.main([str(run_dir / name), "--window", "500"]) == 0
        outs.append(capsys.readouterr().out)
    rows = outs[0].splitlines()[2:]  # one update of 1000 steps, its E_eval at 1000: (0, 500] holds nothing
    assert outs[0] == outs[1] and len(rows) == 1 and rows[0].startswith("| 0.5–1 | ") and "(n=1)" in rows[0]
    for argv, needle in (
        ([str(tiny_checkpoint)], "is neither a results.json nor a last.pt (a best.pt holds no curves)"),
        ([str(run_dir / "missing.json")], "no file at"),
        ([str(run_dir / "last.pt"), "--window", "0"], "--window must be > 0, got 0"),
    ):
        assert trace.main(argv) == 2
        assert needle in capsys.readouterr().err


# -- carry --------------------------------------------------------------------------------------------------------
def test_carry_drops_the_weights_only_where_the_test_alone_is_left(tiny_checkpoint, tmp_path, capsys):
    """A run stopped before its final test, carried without weights: resumed, it trains no further (refused where
    asked to) and writes the results.json the whole run wrote. A running or finished run is refused by name."""
    import fcntl

    carry = load_script(ROOT / "experiments" / "carry.py")
    run_dir, out = tmp_path / "runs" / "r", tmp_path / "out"
    shutil.copytree(tiny_checkpoint.parent, run_dir)
    whole = envs.read_results(run_dir / "results.json")
    assert carry.main([str(run_dir), str(out)]) == 2 and "is finished (results.json)" in capsys.readouterr().err
    (run_dir / "results.json").unlink()
    fd = os.open(run_dir / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as a running trainer holds it
    assert carry.main([str(run_dir), str(out)]) == 2 and "is in use by a trainer: stop it first" in capsys.readouterr().err
    os.close(fd)
    assert carry.main([str(run_dir), str(out)]) == 0
    assert "step 1000, only the final test left: last.pt without weights" in capsys.readouterr().out
    dest = out / "r"
    slim = envs.load_checkpoint(dest / "last.pt")
    assert slim["test_only"] and "agent" not in slim and "optimizer" not in slim
    assert (dest / "last.pt").stat().st_size * 5 < (run_dir / "last.pt").stat().st_size
    assert {p.name for p in dest.iterdir()} >= {"best.pt", "last.pt"} and ".lock" not in {p.name for p in dest.iterdir()}

    script = [sys.executable, str(ROOT / "reparam_ppo_walker.py"), "--resume", str(dest / "last.pt")]
    refused = subprocess.run([*script, "--total-timesteps", "2000"], capture_output=True, text=True, env=ENV, cwd=ROOT)
    assert refused.returncode == 2 and "holds no weights (a test-only checkpoint)" in refused.stderr, refused.stderr
    run_python(script[1:])
    resumed = envs.read_results(dest / "results.json")
    for key in ("eval_curve", "curriculum_curve", "best_step", "test_episodes", "train_time_s"):
        assert resumed[key] == whole[key], key

    for change in ({"iteration": 0}, {"eval_pending": True}):  # training, or an E_eval, left: last.pt goes whole
        ckpt = envs.load_checkpoint(run_dir / "last.pt")
        envs.save_atomic({**ckpt, **change}, run_dir / "last.pt")
        shutil.rmtree(out)
        assert carry.main([str(run_dir), str(out)]) == 0 and "last.pt whole" in capsys.readouterr().out
        assert (out / "r" / "last.pt").read_bytes() == (run_dir / "last.pt").read_bytes()
