"""Honest model selection in the close loop: a candidate is judged on runs it was not fitted on.

The data are made finer than the analysis (K = 5 links per segment and half the default time step,
analysed at K = 10), with an effect outside the catalog: a drive-speed ripple at a fixed 23 Hz.
A ``drive_ripple`` at the sprocket order that puts its line on 23 Hz in one run explains that run
perfectly (the two terms are the same there) — and predicts lines at 15.7, 31.4 and 34.5 Hz in the
others, which the data lack.
"""

import dataclasses

import numpy as np
import pytest

from fitting.close_loop import CloseLoopConfig, _psd_and_errors
from fitting.close_loop_candidates import RunModel, candidate_of
from fitting.close_loop_judge import judge_candidate, predicted_lines, split_runs
from fitting.friction import friction_csv_start, prepare_rail
from fitting.run_residuals import base_frequencies
from fitting.select import RUN_RULE, bic, bin_correlation, spectral_n_eff, welch_dof
from fitting.virtual_rig import run_id, write_virtual_dataset
from jaxchain import build_model, load_dataset, load_params
from jaxchain.params import EffectParams
from jaxchain.rig import Run

K_DATA, K = 5, 10
RUN_IN_S = 5.0
FAST = [(0.15, 50.0, 12), (0.22, 10.0, 12), (0.30, 50.0, 12), (0.22, 50.0, 8)]
CFG = CloseLoopConfig(segment_links=K, run_in_s=RUN_IN_S, fit_friction=False, effect_iterations=3)


@pytest.fixture(scope="module")
def fixed_line(tmp_path_factory):
    runs = [Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in FAST]
    path = write_virtual_dataset(tmp_path_factory.mktemp("fixed") / "ds", load_params(), runs, duration_s=14.0,
                                 segment_links=K_DATA, dt_factor=0.5, seed=11, effects=frozenset({"fixed_ripple"}),
                                 effect_params=EffectParams(fixed_ripple_amplitude=0.012, fixed_ripple_hz=23.0))
    return load_dataset(path)


def test_a_fitted_candidate_whose_lines_are_absent_elsewhere_is_rejected(fixed_line):
    ds = fixed_line
    model = build_model(ds.rig, K)
    pset = load_params()
    current = RunModel(pset.material, pset.drive, {"A": tuple(friction_csv_start(ds, "A"))}, frozenset(),
                        EffectParams())
    data = {"A": prepare_rail(ds, "A", RUN_IN_S, CFG.band)}
    base = _psd_and_errors(model, data["A"], current.spec("A"))[0]
    evidence = "v0.22_m10_A_z12"
    f_rot = base_frequencies(next(r for r in ds.runs if r.run_id == evidence), ds.rig)["sprocket"]
    cand = candidate_of("drive_ripple", {"ripple_ratio": 23.0 / f_rot}, "the 23 Hz line of one run", 1.0,
                        (evidence,))
    fit, held = split_runs(data["A"], cand, CFG.fit_speed_from_m_s)
    assert [r.run_id for r, f in zip(data["A"].runs, fit) if f] == [evidence]
    assert held.sum() == 3
    d = judge_candidate(model, data, ["A"], current, {"A": base}, cand, CFG, None, 0, False)
    f, h = d["fitted_runs"], d["held_out_runs"]
    # on the run it was fitted to it passes the in-sample rule (what the close loop used to apply) …
    assert RUN_RULE.accepts(f["bic_gain"], f["error_before_db"], f["error_after_db"]), d["evidence"]
    # … but the held-out runs get worse, so their BIC gain binds, and its lines are absent there
    assert h["error_after_db"] > h["error_before_db"]
    assert h["bic_gain"] < RUN_RULE.min_bic_gain
    absent = {x["run"] for x in d["predicted_lines"] if not x["present"]}
    assert absent and evidence not in absent
    assert d["accepted"] is False
    assert d["params"]["ripple_amplitude"] == pytest.approx(0.012, rel=0.3)  # it did fit the one run


def test_predicted_lines_are_checked_against_the_data():
    """A synthetic rail: the candidate adds a 12 dB line in both runs; the data have it in the first only."""
    from fitting.friction import RailRuns

    f = np.linspace(0, 100, 401)
    noise = np.array([1e-6, 1e-6])
    base = np.full((2, f.size), 1e-4)
    cand = base.copy()
    cand[:, 120] *= 10 ** 1.2
    meas = base.copy()
    meas[0, 121] *= 10 ** 1.0  # one bin off and 10 dB: present (≥ half the 12 dB predicted)
    meas[1, 120] *= 10 ** 0.3  # 3 dB: absent
    runs = tuple(Run(f"r{i}", 0.2, 10.0, "A", 12) for i in range(2))
    d = RailRuns("A", runs, f, meas, noise, np.ones((2, f.size)), 14.0, 5.0)
    found = predicted_lines(d, base, cand)
    assert [(x["run"], x["present"]) for x in found] == [("r0", True), ("r1", False)]
    assert found[0]["frequency_hz"] == pytest.approx(f[120])
    assert predicted_lines(d, base, base) == []  # nothing predicted, nothing to check


def test_n_eff_and_welch_dof_against_closed_forms():
    # Hann: neighbouring periodogram bins correlate by ρ1 = 2/3, ρ2 = 1/6 (squared: 4/9, 1/36)
    assert bin_correlation(2048) == pytest.approx(1 + 2 * (4 / 9 + 1 / 36), rel=1e-9)
    # Welch 1967, Hann at 50 % overlap: ν = 2K/(1 + 2(1 − 1/K)/36)
    for k in (3, 9):
        assert welch_dof(1024 * (k + 1), 2048) == pytest.approx(2 * k / (1 + 2 * (1 - 1 / k) / 36), rel=1e-3)
    # equal weights: every bin counts; one weight dominating: about one bin
    assert spectral_n_eff(np.ones((1, 350)), 2048) == pytest.approx(350 / bin_correlation(2048))
    w = np.ones((1, 350))
    w[0, 0] = 1e6
    assert spectral_n_eff(w, 2048) == pytest.approx(1.0, abs=0.01)


def test_the_bic_penalty_counts_held_parameters():
    """A ratio read off a line is a parameter: with it counted, a gain of one fitted parameter's penalty
    (ln n) is no longer enough."""
    n = 400.0
    rss0 = 1.0
    rss1 = rss0 * np.exp(-(np.log(n) + 10.5) / n)  # gain 10.5 with k = 1
    assert bic(rss0, n, 0) - bic(rss1, n, 1) > 10
    assert bic(rss0, n, 0) - bic(rss1, n, 2) < 10


def test_a_group_of_different_sidebands_at_different_speeds_belongs_to_its_line():
    """rig-twofold's false lines: the tracker groups 43 Hz + f_z (0.22 m/s) with 2·43 Hz − 2·f_z (0.30 m/s),
    and 2·43 Hz − f_z (0.22 m/s) with 43 Hz + 4·f_z (0.30 m/s). Each line is a sideband of the fixed line in
    its own run (of the fixed frequency, not of its run's pulled peak), so both groups are its companions;
    of a group with one line at no relation, that line is not."""
    from fitting.run_residuals import LineGroup, ResidualLine, attach_companions, base_frequencies
    from jaxchain.rig import load_rig

    rig = load_rig()
    runs = {r.run_id: r for r in (Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in
                                  ((0.22, 50.0, 12), (0.22, 50.0, 8), (0.22, 10.0, 12), (0.30, 50.0, 12),
                                   (0.15, 10.0, 12)))}
    fz = {rid: base_frequencies(r, rig)["meshing"] for rid, r in runs.items()}
    slow, fast = [rid for rid in runs if rid.startswith("v0.22")], "v0.30_m50_A_z12"
    f0, res = 43.0, 100.0 / 409

    def group(freqs: dict[str, float], kind="fixed") -> LineGroup:
        lines = tuple(ResidualLine(rid, f, 15.0, 20.0) for rid, f in freqs.items())
        return LineGroup(kind, None, None, None, float(np.median(list(freqs.values()))), 15.0, lines)

    # the fixed line's residual peak in the fast run pulled 0.33 Hz up, its sideband there 0.57 Hz below
    # 2·f − 2·f_z: both as rig-twofold's v0.30_m50 has them (43.33 Hz, 67.52 Hz)
    fixed = group({**{rid: f0 for rid in runs}, fast: f0 + 0.33})
    upper = group({**{rid: f0 + fz[rid] for rid in slow}, fast: 2 * f0 - 2 * fz[fast] - 0.57})
    second = group({**{rid: 2 * f0 - fz[rid] for rid in slow}, fast: f0 + 4 * fz[fast]})
    stray = group({**{rid: 2 * f0 - fz[rid] for rid in slow}, "v0.15_m10_A_z12": f0 + 7.7})  # at no relation
    parents = attach_companions([fixed, upper, second, stray], runs, rig, res)
    # the stray group's slow lines are 2·f − f_z too: the fixed line takes them, and its one line at no
    # relation is left as a single line
    assert [(p.kind, p.lines) for p in parents] == [("fixed", fixed.lines), ("single", stray.lines[-1:])]
    rel = {g.run_ids: r for r, g in parents[0].companions}
    assert rel == {upper.run_ids: "f + 1·f_z / 2·f − 2·f_z", second.run_ids: "2·f − 1·f_z / f + 4·f_z",
                   stray.run_ids[:-1]: "2·f − 1·f_z"}


def test_a_group_gives_up_the_lines_that_are_another_lines_sidebands():
    """The tracker groups by frequency alone: a group at one fixed frequency can hold the 43 Hz line's lower
    meshing sideband in the runs where 43 − f_z falls there, and lines of no relation in the others. The
    parent takes the sidebands, line by line; what is left stays a group while it still tells a fixed line
    (three runs at two speeds), and goes on as single lines when it does not."""
    from fitting.run_residuals import LineGroup, ResidualLine, attach_companions, base_frequencies
    from jaxchain.rig import load_rig

    rig = load_rig()
    runs = {r.run_id: r for r in (Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in
                                  ((0.30, 50.0, 12), (0.30, 10.0, 12), (0.22, 50.0, 12), (0.22, 10.0, 12),
                                   (0.18, 50.0, 12), (0.05, 50.0, 12)))}
    fz = {rid: base_frequencies(r, rig)["meshing"] for rid, r in runs.items()}
    f0, res = 43.0, 100.0 / 409
    fast = ["v0.30_m50_A_z12", "v0.30_m10_A_z12"]
    at = f0 - fz[fast[0]]  # where the sideband sits at 0.30 m/s; elsewhere a line there is no sideband

    def group(freqs: dict[str, float]) -> LineGroup:
        lines = tuple(ResidualLine(rid, f, 15.0, 20.0) for rid, f in freqs.items())
        return LineGroup("fixed", None, None, None, float(np.median(list(freqs.values()))), 15.0, lines)

    fixed = group({rid: f0 for rid in runs})
    for rid in runs:  # at 0.30 m/s 43 − f_z sits there; elsewhere no relation to 43 Hz does (43 − 2·f_z would at 0.15)
        near = [abs(at - (m * f0 + k * fz[rid])) for m in (1, 2) for k in range(-4, 5)]
        assert (min(near) < 1e-9) == (rid in fast)
        assert rid in fast or min(near) > 1.0
    for others, stays in ((["v0.22_m50_A_z12", "v0.18_m50_A_z12"], False),
                          (["v0.22_m50_A_z12", "v0.22_m10_A_z12", "v0.05_m50_A_z12"], True)):
        mixed = group({rid: at for rid in fast + others})
        parents = attach_companions([fixed, mixed], runs, rig, res)
        assert parents[0].lines == fixed.lines
        assert [(r, set(g.run_ids)) for r, g in parents[0].companions] == [("f − 1·f_z", set(fast))]
        rest = parents[1:]
        if stays:
            assert [(g.kind, set(g.run_ids)) for g in rest] == [("fixed", set(others))]
        else:
            assert sorted((g.kind, g.run_ids) for g in rest) == sorted(("single", (rid,)) for rid in others)


def test_sidebands_and_harmonics_belong_to_their_line():
    """The issue's case on a synthetic line list: a fixed 37 Hz line in every run, its lower meshing
    sideband 37 − f_z in three runs at two speeds (which on its own groups as a sprocket order), its
    harmonic at 74 Hz, a sprocket sideband in one run — and a real gear-stage line at sprocket order 17.3."""
    from fitting.run_residuals import ResidualLine, attach_companions, base_frequencies, group_lines
    from jaxchain.rig import load_rig

    rig = load_rig()
    runs = {r.run_id: r for r in (Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in
                                  ((0.3012, 10.0, 12), (0.3012, 50.0, 12), (0.2208, 50.0, 8), (0.22, 10.0, 12),
                                   (0.15, 50.0, 12), (0.08, 10.0, 12)))}
    base = {rid: base_frequencies(r, rig) for rid, r in runs.items()}
    lines = [ResidualLine(rid, 37.0, 25.0, 30.0) for rid in runs]
    sidebands = ["v0.30_m10_A_z12", "v0.30_m50_A_z12", "v0.22_m50_A_z8"]
    lines += [ResidualLine(rid, f, 12.0, 15.0) for rid, f in zip(sidebands, (27.80, 27.86, 30.45))]  # the issue's
    lines += [ResidualLine(rid, 74.0, 11.0, 14.0) for rid in list(runs)[:3]]
    lines += [ResidualLine("v0.15_m50_A_z12", 37.0 + base["v0.15_m50_A_z12"]["sprocket"], 10.5, 12.0)]
    gear = list(runs)[2:6]
    lines += [ResidualLine(rid, 17.3 * base[rid]["sprocket"], 20.0, 25.0) for rid in gear]
    lines += [ResidualLine("v0.08_m10_A_z12", 61.3, 10.2, 11.0)]  # unrelated, one run
    res = 100.0 / 409
    groups = group_lines(lines, runs, rig, res)
    trap = [g for g in groups if g.kind == "order" and set(g.run_ids) == set(sidebands)]
    assert trap and trap[0].family == "sprocket"  # what used to become a drive_ripple candidate
    parents = attach_companions(groups, runs, rig, res)
    by_kind = {(g.kind, round(g.frequency_hz, 1) if g.kind != "order" else round(g.order, 1)): g for g in parents}
    assert set(by_kind) == {("fixed", 37.0), ("order", 17.3), ("single", 61.3)}
    rel = {r: set(g.run_ids) for r, g in by_kind[("fixed", 37.0)].companions}
    assert rel == {"f − 1·f_z": set(sidebands), "2·f": set(list(runs)[:3]), "f + 1·f_s": {"v0.15_m50_A_z12"}}
    assert by_kind[("order", 17.3)].companions == ()
    assert [c["relation"] for c in by_kind[("fixed", 37.0)].to_json()["companions"]] == [
        r for r, _ in by_kind[("fixed", 37.0)].companions]

    # the fixed line and its companions are left out of the candidates' fits and judgements; the gear line is not
    from fitting.close_loop_residuals import fixed_line_bins, without_lines
    from fitting.friction import RailRuns

    out = fixed_line_bins(parents)
    assert sorted(out) == sorted((line.run_id, line.frequency_hz) for g in (by_kind[("fixed", 37.0)],
                                 *(c for _, c in by_kind[("fixed", 37.0)].companions)) for line in g.lines)
    assert not any(f == pytest.approx(17.3 * base[rid]["sprocket"]) for rid, f in out)
    f = np.arange(410) * res
    order = tuple(runs.values())
    d = RailRuns("A", order, f, np.ones((len(order), f.size)), np.ones(len(order)), np.ones((len(order), f.size)),
                 14.0, 5.0)
    w = without_lines(d, out).weights
    for i, r in enumerate(order):
        theirs = [x for rid, x in out if rid == r.run_id]
        near = np.array([any(abs(x - fi) <= 2.5 * res for x in theirs) for fi in f])
        assert np.array_equal(w[i] == 0, near)  # ±2 bins around each of the run's own lines, nothing else


def test_a_fixed_line_gets_a_nuisance_ripple_only_where_its_source_drives_the_chain(fixed_line):
    """The drive ripple at 23 Hz explains the data away from its line (its sidebands and what it excites),
    so the nuisance is kept, at the amplitude the data were made with; the same line added to the
    spectra alone, as a sensor's hum would be, predicts nothing there, and the nuisance is refused."""
    from fitting.close_loop_nuisance import offer_nuisance

    ds, pset = fixed_line, load_params()
    fine = build_model(ds.rig, K_DATA)
    current = RunModel(pset.material, pset.drive, {"A": tuple(friction_csv_start(ds, "A"))}, frozenset(),
                       EffectParams())
    data = prepare_rail(ds, "A", RUN_IN_S, CFG.band)
    lines = [(r.run_id, 23.0) for r in data.runs]
    group = {"frequency_hz": 23.0, "lines": lines, "order_locked": False}
    offer = offer_nuisance(fine, data, current, group, lines, RUN_RULE.min_bic_gain)
    assert offer["kept"], offer
    assert offer["masked_cost_with"] < offer["masked_cost_without"] - RUN_RULE.min_bic_gain
    assert offer["amplitude"] == pytest.approx(0.012, rel=0.15)  # the line's power alone sets it
    # the hum: the model's own spectrum (no ripple) with the data's line bins pasted in
    base = _psd_and_errors(fine, data, current.spec("A"))[0]
    near = np.abs(data.frequency_Hz - 23.0) <= 2.5 * (data.frequency_Hz[1] - data.frequency_Hz[0])
    hum = dataclasses.replace(data, psd=np.where(near[None], data.psd, base))
    refused = offer_nuisance(fine, hum, current, group, lines, RUN_RULE.min_bic_gain)
    assert not refused["kept"], refused
    assert refused["amplitude"] == pytest.approx(offer["amplitude"], rel=0.05)  # the same line, matched alike
