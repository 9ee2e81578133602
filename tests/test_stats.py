"""Statistics over seeds (core/stats.py): hand-computed values, bootstrap behaviour, equality with
rliable's own functions, input errors, figures, and their use by experiments/sample_efficiency.py."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ma2cl.core import stats, stats_plots

ROOT = Path(__file__).resolve().parents[1]
REPS = 2_000


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def rliable():
    from rliable import library, metrics

    return library, metrics


# --- hand-computed values -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "scores, expected",
    [
        ([1, 2, 3, 4], 2.5),  # one cut from each end: mean(2, 3)
        ([8, 1, 7, 2, 6, 3, 5, 4], 4.5),  # two cut: mean(3, 4, 5, 6)
        ([3, 1, 2], 2.0),  # fewer than 4 values: nothing cut, the mean
        ([1, 2, 3, 4, 100], 3.0),  # int(1.25) = 1 cut: the outlier goes
        ([[0, 10], [1, 100], [2, 3], [50, 4]], 4.75),  # runs and tasks pooled: mean(2, 3, 4, 10)
    ],
)
def test_iqm_of_known_arrays(scores, expected):
    assert stats.iqm(scores) == pytest.approx(expected)


def test_normalise_maps_reference_returns_to_0_and_1():
    returns = np.array([[0.0, 50.0], [100.0, 75.0]])  # [runs, tasks]
    got = stats.normalise(returns, low=[0.0, 50.0], high=[100.0, 100.0])
    np.testing.assert_allclose(got, [[0.0, 0.0], [1.0, 0.5]])
    with pytest.raises(ValueError, match="high and low reference returns must differ"):
        stats.normalise(returns, low=1.0, high=1.0)


def test_aggregate_point_estimates_by_hand():
    scores = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]])  # task means 2.5 and 25
    agg = stats.aggregate({"v": scores}, reps=REPS)["v"]
    assert agg["iqm"] == pytest.approx(9.25)  # sorted 1 2 3 4 10 20 30 40, middle four: 3 4 10 20
    assert agg["mean"] == pytest.approx(13.75)
    assert agg["median"] == pytest.approx(13.75)
    assert (agg["runs"], agg["tasks"]) == (4, 2)


def test_probability_of_improvement_by_hand():
    # 3 beats 1, ties 3, loses to 5; 4 beats 1 and 3, loses to 5: (1 + 0.5 + 2) / 6 pairs
    poi = stats.probability_of_improvement([[3.0], [4.0]], [[1.0], [3.0], [5.0]], reps=REPS)
    assert poi["probability"] == pytest.approx(3.5 / 6)


def test_performance_profile_by_hand():
    scores = np.array([[0.1, 0.9], [0.5, 0.2]])
    prof = stats.performance_profile({"v": scores}, taus=[0.0, 0.3, 1.0], reps=REPS)["v"]
    np.testing.assert_allclose(prof["fraction"], [1.0, 0.5, 0.0])
    assert prof["ci"][0][0] == prof["ci"][1][0] == 1.0  # every resample is above tau = 0
    assert prof["ci"][0][2] == prof["ci"][1][2] == 0.0


# --- bootstrap behaviour --------------------------------------------------------------------------


def test_intervals_contain_the_point_estimates_and_repeat_with_the_seed():
    rng = np.random.default_rng(0)
    scores = {"a": rng.normal(size=(5, 3)), "b": rng.normal(size=(7, 3)) + 1.0}
    first = stats.aggregate(scores, reps=REPS, seed=3)
    for agg in first.values():
        for key in ("iqm", "mean", "median"):
            low, high = agg[f"{key}_ci"]
            assert low <= agg[key] <= high and low < high
    assert stats.aggregate(scores, reps=REPS, seed=3) == first
    assert stats.aggregate(scores, reps=REPS, seed=4)["a"]["iqm_ci"] != first["a"]["iqm_ci"]
    # a variant's interval does not depend on the other variants passed with it
    assert stats.aggregate({"b": scores["b"]}, reps=REPS, seed=3)["b"] == first["b"]


def test_interval_shrinks_with_more_runs():
    rng = np.random.default_rng(1)
    widths = []
    for runs in (4, 16, 64):
        ci = stats.aggregate({"v": rng.normal(size=(runs, 1))}, reps=REPS)["v"]["iqm_ci"]
        widths.append(ci[1] - ci[0])
    assert widths[0] > widths[1] > widths[2]


def test_probability_of_improvement_of_a_clearly_better_variant_is_1():
    rng = np.random.default_rng(2)
    worse = rng.normal(size=(5, 2))
    poi = stats.probability_of_improvement(worse + 10.0, worse, reps=REPS)
    assert poi["probability"] == 1.0 and poi["ci"] == [1.0, 1.0]
    assert stats.probability_of_improvement(worse, worse + 10.0, reps=REPS)["probability"] == 0.0


def test_probability_of_improvement_of_identical_distributions_is_one_half():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(200, 1)), rng.normal(size=(200, 1))
    poi = stats.probability_of_improvement(x, y, reps=REPS, seed=0)
    assert abs(poi["probability"] - 0.5) < 0.06
    assert poi["ci"][0] < 0.5 < poi["ci"][1]
    assert stats.probability_of_improvement(x, x, reps=REPS)["probability"] == 0.5


def test_sample_efficiency_gives_the_iqm_at_each_point_inside_its_band():
    rng = np.random.default_rng(4)
    curves = np.cumsum(rng.random((6, 2, 5)), axis=-1)  # [runs, tasks, points]
    curve = stats.sample_efficiency({"v": curves}, reps=REPS)["v"]
    np.testing.assert_allclose(curve["iqm"], [stats.iqm(curves[..., p]) for p in range(5)])
    low, high = np.array(curve["iqm_ci"])
    assert np.all(low <= curve["iqm"]) and np.all(np.array(curve["iqm"]) <= high)


# --- the same numbers as rliable ------------------------------------------------------------------


def test_aggregate_equals_rliable(rliable):
    library, metrics = rliable
    scores = np.random.default_rng(5).normal(size=(5, 3))
    ours = stats.aggregate({"v": scores}, reps=100, seed=7)["v"]
    np.random.seed(7)  # rliable resamples from NumPy's global random state

    def funcs(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_median(x)])

    point, ci = library.get_interval_estimates({"v": scores}, funcs, reps=100)
    np.testing.assert_allclose([ours["iqm"], ours["mean"], ours["median"]], point["v"], rtol=1e-12)
    np.testing.assert_allclose(np.array([ours["iqm_ci"], ours["mean_ci"], ours["median_ci"]]).T, ci["v"], rtol=1e-12)
    assert ours["iqm"] == pytest.approx(metrics.aggregate_iqm(scores), rel=1e-12)


@pytest.mark.parametrize("runs_y", [4, 3])  # equal and unequal numbers of runs
def test_probability_of_improvement_equals_rliable(rliable, runs_y):
    library, metrics = rliable
    rng = np.random.default_rng(6)
    x, y = rng.normal(size=(4, 2)) + 0.3, rng.normal(size=(runs_y, 2))
    ours = stats.probability_of_improvement(x, y, reps=100, seed=3)
    np.random.seed(3)
    point, ci = library.get_interval_estimates({"x,y": [x, y]}, metrics.probability_of_improvement, reps=100)
    assert ours["probability"] == pytest.approx(point["x,y"], rel=1e-12)
    np.testing.assert_allclose(ours["ci"], ci["x,y"][:, 0], rtol=1e-12)


def test_performance_profile_equals_rliable(rliable):
    library, _ = rliable
    scores = np.random.default_rng(7).normal(size=(5, 2))
    taus = np.linspace(-2.0, 2.0, 9)
    ours = stats.performance_profile({"v": scores}, taus, reps=100, seed=5)["v"]
    np.random.seed(5)
    point, ci = library.create_performance_profile({"v": scores}, taus, reps=100)
    np.testing.assert_allclose(ours["fraction"], point["v"])
    np.testing.assert_allclose(ours["ci"], ci["v"])


def test_sample_efficiency_equals_rliable(rliable):
    library, metrics = rliable
    curves = np.random.default_rng(8).normal(size=(4, 2, 6))
    ours = stats.sample_efficiency({"v": curves}, reps=100, seed=2)["v"]
    np.random.seed(2)

    def iqm_per_point(x):
        return np.array([metrics.aggregate_iqm(x[..., p]) for p in range(x.shape[-1])])

    point, ci = library.get_interval_estimates({"v": curves}, iqm_per_point, reps=100)
    np.testing.assert_allclose(ours["iqm"], point["v"], rtol=1e-12)
    np.testing.assert_allclose(ours["iqm_ci"], ci["v"], rtol=1e-12)


# --- errors ---------------------------------------------------------------------------------------


def test_bad_shapes_name_the_variant_and_the_expected_shape():
    with pytest.raises(
        ValueError, match=r"variant 'scratch': expected scores of shape \[runs, tasks\], got shape \(3,\)"
    ):
        stats.aggregate({"scratch": np.zeros(3)})
    with pytest.raises(ValueError, match=r"variant 'aux': expected scores of shape \[runs, tasks, points\]"):
        stats.sample_efficiency({"aux": np.zeros((3, 4))})
    with pytest.raises(ValueError, match="variant 'pretrained': a bootstrap interval needs at least 2 runs, got 1"):
        stats.aggregate({"pretrained": np.zeros((1, 2))})
    with pytest.raises(ValueError, match="variant 'y': a bootstrap interval needs at least 2 runs"):
        stats.probability_of_improvement(np.zeros((3, 1)), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="x has 2 tasks and y has 1"):
        stats.probability_of_improvement(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="variant 'v': scores contain NaN"):
        stats.performance_profile({"v": [[0.0], [np.nan]]}, taus=[0.5])
    with pytest.raises(ValueError, match="taus must be a non-empty 1-D list"):
        stats.performance_profile({"v": np.zeros((3, 1))}, taus=[])
    with pytest.raises(ValueError, match="at least one variant"):
        stats.aggregate({})
    with pytest.raises(ValueError, match="reps: expected a positive whole number"):
        stats.aggregate({"v": np.zeros((3, 1))}, reps=0)
    with pytest.raises(ValueError, match="iqm: expected at least one score"):
        stats.iqm([])


# --- figures --------------------------------------------------------------------------------------


def test_figures_are_written_headless(tmp_path):
    rng = np.random.default_rng(9)
    curves = stats.sample_efficiency({"scratch": rng.random((3, 1, 4)), "aux": rng.random((3, 1, 4))}, reps=REPS)
    scores = {"scratch": rng.random((3, 2)), "aux": rng.random((3, 2)) + 0.5}
    pairs = {"aux > scratch": stats.probability_of_improvement(scores["aux"], scores["scratch"], reps=REPS)}
    profiles = stats.performance_profile(scores, np.linspace(0, 1.5, 7), reps=REPS)
    figures = {
        "curves": stats_plots.plot_sample_efficiency(curves, [0, 100, 200, 300]),
        "poi": stats_plots.plot_probability_of_improvement(pairs),
        "profile": stats_plots.plot_performance_profile(profiles),
    }
    for name, fig in figures.items():
        fig.savefig(tmp_path / f"{name}.png")
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the interval bar spans the interval; the axes were given: the figure drawn into is returned
    ax = stats_plots.new_axes()
    assert stats_plots.plot_probability_of_improvement(pairs, ax=ax) is ax.figure
    bar = ax.patches[0]
    assert (bar.get_x(), bar.get_x() + bar.get_width()) == pytest.approx(tuple(pairs["aux > scratch"]["ci"]))


# --- the study scripts ----------------------------------------------------------------------------


def _study_results(seeds: list[int]) -> dict:
    se = _script("sample_efficiency")
    rng = np.random.default_rng(10)
    env = {}
    for variant, shift in (("scratch", 0.0), ("pretrained", 50.0)):
        values = rng.normal(size=(len(seeds), 3)) * 10 + shift + np.arange(3) * 20  # [seeds, evals]
        env[f"mappo/{variant}"] = {
            "steps": [100, 200, 300],
            "mean": values.mean(0).tolist(),
            **se.curve_summary(values),
            "final": values[:, -1].tolist(),
            "curve_mean": values.mean(1).tolist(),
            "steps_to_scratch_final": 300,
        }
    config = {"steps": 300, "seeds": seeds, "run_envs": 2, "workers": 1, "pretrain_steps": 10}
    return {"config": config, "envs": {"drones/flock": env}}


def test_sample_efficiency_tables_report_iqm_bootstrap_interval_and_mean(tmp_path):
    se = _script("sample_efficiency")
    results = _study_results([0, 1, 2])
    table = se.markdown(results)
    final = results["envs"]["drones/flock"]["mappo/pretrained"]["final"]
    agg = stats.aggregate({"seeds": np.array(final)[:, None]}, seed=se.STATS_SEED)["seeds"]
    assert f"{agg['iqm']:.1f} [{agg['iqm_ci'][0]:.1f}, {agg['iqm_ci'][1]:.1f}] (mean {agg['mean']:.1f})" in table
    assert "| mappo/pretrained |" in table and "1.00 [1.00, 1.00]" in table  # clearly above scratch
    se.plot("drones/flock", results["envs"]["drones/flock"], tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_sample_efficiency_with_one_seed_reports_values_without_interval(tmp_path):
    se = _script("sample_efficiency")
    results = _study_results([0])
    env = results["envs"]["drones/flock"]
    assert env["mappo/scratch"]["iqm_ci"] is None
    row = next(line for line in se.markdown(results).splitlines() if line.startswith("| mappo/pretrained"))
    assert row.startswith(f"| mappo/pretrained | {env['mappo/pretrained']['final'][0]:.1f} |") and "| - |" in row
    se.plot("drones/flock", env, tmp_path / "curves.png")
