"""What a fit's posterior file keeps (`bayes_rmab.inference.storage`): the plan's rule with small
thresholds, thinned fits (draws paired across sites, diagnostics from every draw, notes in the file),
the written file read back and used by report and plan, and compression that shrinks the file."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

from bayes_rmab.core.data import RMABDataset, load_dataset, save_dataset
from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout
from bayes_rmab.inference.fitting import fit, load_fit
from bayes_rmab.inference.methods import NUTS, VI
from bayes_rmab.inference.storage import (KEPT_ARM_SITES, Storage, as_storage, storage_notes, storage_plan,
                                          write_netcdf)

# one draw's sites of a cohort of 30 in 3 groups, 2 states
N = 30
SHAPES = {"rewards": (N, 2), "transitions": (N, 2, 2, 2), "z": (N,), "increments": (N, 1), "group_spread": (3, 1)}
SMALL = Storage(max_values=30 * 300, min_draws=4, arm_sites_max_arms=10, pointwise_max_arms=10)


def plan(storage=SMALL, **options):
    settings = dict(chains=2, n_draws=100, n_arms=N, storage=storage)
    return storage_plan(SHAPES, **{**settings, **options})


# --- the rule ----------------------------------------------------------------------------------------


def test_above_the_threshold_only_the_reported_per_arm_sites_are_kept():
    decided = plan()
    assert decided.dropped == ("increments", "z")  # per-arm, not read by summary, report or plan
    assert set(KEPT_ARM_SITES).isdisjoint(decided.dropped) and "group_spread" not in decided.dropped
    assert "increments, z" in decided.notes[0] and "N = 30" in decided.notes[0]
    assert plan(Storage(arm_sites_max_arms=N)).dropped == ()  # at the threshold, everything


def test_draws_are_thinned_evenly_within_the_bound():
    decided = plan()
    per_draw = N * 2 + N * 8 + 3  # rewards, transitions, group_spread
    assert decided.thinned and decided.n_draws == 100
    assert decided.draws.size == SMALL.max_values // (per_draw * 2)  # 2 chains
    assert decided.draws.size * 2 * per_draw <= SMALL.max_values
    steps = np.diff(decided.draws)
    assert decided.draws[0] == 0 and decided.draws[-1] == 99 and steps.max() - steps.min() <= 1
    assert any("draws per chain kept (evenly spaced; the diagnostics read every draw)" in note for note in decided.notes)
    # VI's draws are independent: the first ones
    assert np.array_equal(plan(sampled=True).draws, np.arange(decided.draws.size))
    # never fewer than min_draws in all (2 chains: 5 each), then the bound gives way
    tiny = plan(Storage(max_values=1, min_draws=10, arm_sites_max_arms=10))
    assert tiny.draws.size == 5
    # a small fit keeps every draw and says nothing
    whole = plan(Storage())
    assert not whole.thinned and whole.notes == () and whole.pointwise and whole.predictive


def test_pointwise_by_size_or_when_asked():
    assert not plan().pointwise and not plan().predictive
    assert any("--pointwise" in note for note in plan().notes)
    asked = plan(SMALL._replace(pointwise=True))
    assert asked.pointwise and asked.predictive and not any("pointwise" in note for note in asked.notes)
    assert not plan(Storage(pointwise=False)).pointwise  # refused below the threshold too
    assert plan(Storage(pointwise_max_arms=N)).pointwise


def test_storage_is_checked():
    assert as_storage(None) == Storage()
    with pytest.raises(TypeError, match="Storage"):
        as_storage({"max_values": 10})
    with pytest.raises(ValueError, match="min_draws"):
        as_storage(Storage(min_draws=0))


# --- thinned fits ----------------------------------------------------------------------------------------

SHORT_NUTS = NUTS(num_warmup=5, num_samples=20, num_chains=2)
N_SMALL = 4


def quiet(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit(*args, progress_bar=False, **kwargs)


@pytest.fixture(scope="module")
def small_dataset():
    problem = random_rmab(jax.random.key(0), N_SMALL, 2, budget=1, discount=0.9)
    trajectories = rollout(jax.random.key(2), problem, random_rewards(jax.random.key(1), N_SMALL, 2),
                           n_trajectories=3, horizon=5, temperature=0.1)
    return RMABDataset(problem, trajectories)


@pytest.fixture(scope="module")
def nuts_pair(small_dataset):
    """The same NUTS run kept whole and thinned (per-arm sites dropped above 2 arms, a few draws a chain)."""
    whole = quiet(small_dataset, method=SHORT_NUTS, seed=0)
    sites = {name: value.shape[2:] for name, value in whole.idata.posterior.data_vars.items()}
    kept = sum(int(np.prod(shape)) for name, shape in sites.items()
               if name in KEPT_ARM_SITES or not shape or shape[0] != N_SMALL)
    storage = Storage(max_values=kept * 2 * 7, min_draws=2, arm_sites_max_arms=2, pointwise_max_arms=2)
    return whole, quiet(small_dataset, method=SHORT_NUTS, seed=0, storage=storage)


def test_thinned_nuts_keeps_paired_draws_of_the_same_run(nuts_pair):
    whole, thinned = nuts_pair
    posterior = thinned.idata.posterior
    draws = posterior["draw"].values
    kept = posterior.sizes["draw"]
    assert 2 <= kept < SHORT_NUTS.num_samples and posterior.sizes["chain"] == 2
    assert draws[0] == 0 and draws[-1] == SHORT_NUTS.num_samples - 1 and np.ptp(np.diff(draws)) <= 1
    dropped = [name for name in whole.idata.posterior.data_vars if name not in posterior.data_vars]
    assert dropped and all(whole.idata.posterior[name].sizes.get("arm") for name in dropped)
    for name in posterior.data_vars:  # every kept site at the same draws of the same chains: paired
        np.testing.assert_array_equal(posterior[name].values, whole.idata.posterior[name].sel(draw=draws).values)
    np.testing.assert_array_equal(thinned.idata.sample_stats["diverging"].values,
                                  whole.idata.sample_stats["diverging"].sel(draw=draws).values)
    # the diagnostics read every draw, before the thinning
    assert [str(p) for p in thinned.problems] == [str(p) for p in whole.problems]
    notes = storage_notes(posterior)
    assert notes == thinned.storage_notes and len(notes) == 3
    assert all(name in notes[0] for name in dropped)
    assert f"{kept} of 20 draws per chain kept (evenly spaced; the diagnostics read every draw)" in notes[1] and "--pointwise" in notes[2]
    assert "log_likelihood" in whole.idata.groups() and "log_likelihood" not in thinned.idata.groups()
    assert "posterior_predictive" not in thinned.idata.groups()
    assert whole.storage_notes == () and "stored:" not in str(whole)
    text = str(thinned)
    assert all(f"  stored: {note}" in text for note in notes)
    assert thinned.summary().attrs["storage"] == list(notes)


def test_thinned_posterior_file_reads_back(nuts_pair, tmp_path):
    _, thinned = nuts_pair
    back = load_fit(thinned.save(tmp_path / "posterior.nc"))
    assert back.storage_notes == thinned.storage_notes
    # float32 in the file: 7 significant digits of these float64 draws (the tests run with x64)
    np.testing.assert_allclose(back.reward_draws(), thinned.reward_draws(), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(back.idata.posterior["draw"].values, thinned.idata.posterior["draw"].values)
    assert [str(p) for p in back.problems] == [str(p) for p in thinned.problems]


def test_compression_shrinks_the_file_and_loses_nothing(tmp_path):
    """The same InferenceData written raw (float64, uncompressed) and as `save` writes it."""
    from bayes_rmab.inference._arviz import az

    rng = np.random.default_rng(0)
    p = rng.beta(5, 2, size=(2, 50, 200, 2, 2, 1))
    idata = az.from_dict(posterior={"transitions": np.concatenate([p, 1 - p], -1),
                                    "rewards": rng.normal(size=(2, 50, 200, 1)).astype(np.float32)},
                         constant_data={"states": rng.integers(0, 2, size=(1, 8, 200))})
    raw, compact, plain, exact = (tmp_path / f"{name}.nc" for name in ("raw", "compact", "plain", "exact"))
    idata.to_netcdf(str(raw), compress=False, engine="h5netcdf")
    write_netcdf(idata, compact)
    write_netcdf(idata, plain, compress=False)
    write_netcdf(idata, exact, float32=False)
    sizes = {path.stem: path.stat().st_size for path in (raw, compact, plain, exact)}
    assert sizes["compact"] < sizes["plain"] < sizes["raw"], sizes  # float32, then shuffle + zlib
    assert sizes["exact"] < sizes["raw"], sizes  # shuffle + zlib alone
    np.testing.assert_array_equal(az.from_netcdf(str(exact), engine="h5netcdf").posterior["transitions"].values,
                                  idata.posterior["transitions"].values)
    back = az.from_netcdf(str(compact), engine="h5netcdf")
    assert back.posterior["transitions"].dtype == np.float32
    np.testing.assert_array_equal(back.posterior["transitions"].values, idata.posterior["transitions"].values.astype(np.float32))
    np.testing.assert_array_equal(back.posterior["rewards"].values, idata.posterior["rewards"].values)
    np.testing.assert_array_equal(back.constant_data["states"].values, idata.constant_data["states"].values)
    # written again from the file read back: the same layout (the read encodings are not reused)
    again = tmp_path / "again.nc"
    write_netcdf(back, again)
    assert abs(again.stat().st_size - sizes["compact"]) < 0.05 * sizes["compact"]


# --- report and plan on a thinned posterior --------------------------------------------------------------


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A 13-beneficiary demo cohort through ingest, fitted by VI with thresholds below its size."""
    from bayes_rmab.workflow.cli import main
    from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs

    folder = tmp_path_factory.mktemp("storage")
    cohort = demo_cohort(0, n_per_group=(4, 5, 4), budget=2, weeks=8, current_rule="weighted")
    logs, beneficiaries = write_demo_csvs(folder, cohort, 1)
    data = folder / "data.nc"
    assert main(["ingest", str(logs), str(beneficiaries), "--out", str(data), "--budget", "2", "--rate", "1.0",
                 "--seed", "3", "--quiet"]) == 0
    dataset = load_dataset(data)
    storage = Storage(max_values=13 * 10 * 40, min_draws=4, arm_sites_max_arms=5, pointwise_max_arms=5)
    thinned = quiet(dataset, model="hierarchical", method=VI(num_steps=100, num_samples=200), storage=storage)
    asked = quiet(dataset, model="hierarchical", method=VI(num_steps=100, num_samples=20),
                  storage=storage._replace(pointwise=True))
    return folder, data, thinned, asked


def test_vi_draws_no_more_than_it_keeps(demo):
    _, _, thinned, asked = demo
    posterior = thinned.idata.posterior
    assert 4 <= posterior.sizes["draw"] < 200 and "transitions" in posterior and "z" not in posterior
    assert any("of 200 draws per chain kept (the first: VI" in note for note in thinned.storage_notes)
    assert "log_likelihood" not in thinned.idata.groups()
    # pointwise=True: the log-likelihood and the predictive actions above the threshold too
    assert "log_likelihood" in asked.idata.groups() and "posterior_predictive" in asked.idata.groups()
    assert not any("pointwise" in note for note in asked.storage_notes)


def test_report_and_plan_read_a_thinned_posterior(demo):
    from bayes_rmab.workflow.cli import EXIT_OK, main

    folder, data, thinned, _ = demo
    posterior = thinned.save(folder / "posterior.nc")
    assert main(["report", str(data), str(posterior), "--out", str(folder / "report.html"), "--draws", "10",
                 "--quiet"]) == EXIT_OK
    assert main(["plan", str(data), str(posterior), "--out", str(folder / "plan.csv"), "--quiet"]) == EXIT_OK
    assert (folder / "report.html").stat().st_size > 0 and (folder / "plan.csv").stat().st_size > 0


def test_summary_command_says_what_was_stored(demo, capsys):
    from bayes_rmab.workflow.cli import main

    folder, _, thinned, _ = demo
    posterior = thinned.save(folder / "summary.nc")
    capsys.readouterr()
    main(["summary", str(posterior)])
    out = capsys.readouterr().out
    assert all(f"  stored: {note}" in out for note in thinned.storage_notes)


def test_cli_pointwise_flag_reaches_the_fit(tmp_path, monkeypatch):
    import bayes_rmab.inference.fitting as fitting
    from bayes_rmab.workflow.cli import build_parser, main

    seen = {}

    def stop(dataset, **options):
        seen.update(options)
        raise KeyboardInterrupt

    assert build_parser().parse_args(["fit", "d.nc", "--out", "x.nc"]).pointwise is False
    monkeypatch.setattr(fitting, "fit", stop)
    data = tmp_path / "data.nc"
    problem = random_rmab(jax.random.key(0), N_SMALL, 2, budget=1, discount=0.9)
    trajectories = rollout(jax.random.key(2), problem, random_rewards(jax.random.key(1), N_SMALL, 2),
                           n_trajectories=1, horizon=4, temperature=0.1)
    save_dataset(RMABDataset(problem, trajectories), data)
    main(["fit", str(data), "--out", str(tmp_path / "p.nc"), "--method", "map", "--pointwise", "--quiet"])
    assert seen["storage"] == Storage(pointwise=True)
    seen.clear()
    main(["fit", str(data), "--out", str(tmp_path / "p.nc"), "--method", "map", "--quiet"])
    assert seen["storage"] is None


def test_cli_threshold_literal_is_the_librarys():
    from bayes_rmab.workflow import cli

    assert cli._POINTWISE_MAX_ARMS == Storage().pointwise_max_arms


@pytest.mark.slow  # two VI fits, each compiled: about 50 s
def test_vi_leaves_out_sites_without_drawing_them(small_dataset):
    """Above the threshold VI's draws skip the sites the file drops (`vi_samples(dropped=...)`) and
    nothing is recomputed for the file; the kept draws are those of the same fit keeping every site
    (the reference: the same keys, every site drawn), to rounding."""
    dataset = RMABDataset(small_dataset.problem, small_dataset.trajectories,
                          transition_concentration=20 * small_dataset.problem.transitions)
    method = VI(num_steps=5, num_samples=6)
    whole = quiet(dataset, method=method, transition_mode="joint", seed=1)
    lean = quiet(dataset, method=method, transition_mode="joint", seed=1,
                 storage=Storage(arm_sites_max_arms=2, pointwise_max_arms=2))
    assert "transitions_unconstrained" in whole.idata.posterior and "z" in whole.idata.posterior
    assert set(lean.idata.posterior.data_vars) == {"rewards", "transitions"}
    assert "log_likelihood" not in lean.idata.groups() and "posterior_predictive" not in lean.idata.groups()
    for name in ("rewards", "transitions"):
        np.testing.assert_allclose(lean.idata.posterior[name].values, whole.idata.posterior[name].values,
                                   rtol=1e-10, atol=1e-12)
