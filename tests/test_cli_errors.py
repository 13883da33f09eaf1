"""Bad input as a new user types it: one line naming the option (or file and place) and what is accepted, exit 2.

The first four are issue 15's: each ran (or ended in a traceback) before the run conditions were checked.
"""

from __future__ import annotations

import json
import re

import pytest

from jaxchain.cli import main

PARAMS = """[material]
p1_N_per_mm = 1200.0
p2_N_per_mm = 2500.0
p3_Ns_per_mm = 1000.0
p4_per_mm = 3.0
p5_s_per_mm = 1.5

[friction.A]
mu0 = {mu0}
G_s_per_m = 0.25
H_m_per_N = 0.0002
"""
SIM = ["simulate", "--duration", "0.1", "--segment-links", "90"]

CASES = {
    "negative load (diverged at t = 0.002 s)": (SIM + ["--speed", "0.2", "--load", "-50", "--rail", "A"],
                                               r"--load: expected a number ≥ 0 kg, got -50\.0$"),
    "unknown rail (KeyError traceback)": (SIM + ["--speed", "0.2", "--load", "50", "--rail", "Q"],
                                          r"--rail: expected one of A, B, got 'Q'$"),
    "2-tooth sprocket (ran)": (SIM + ["--speed", "0.2", "--load", "50", "--teeth", "2"], r"--teeth: expected .*≥ 6"),
    "negative speed (ran backwards)": (SIM + ["--speed", "-0.2", "--load", "50"],
                                       r"--speed: expected a number > 0 and ≤ 10 m/s \(reverse running is not "),
    "speed in mm/s": (SIM + ["--speed", "220", "--load", "50"], r"--speed: .* got 220\.0$"),
    "NaN speed": (SIM + ["--speed", "nan", "--load", "50"], r"--speed: .* got nan$"),
    "infinite load": (SIM + ["--speed", "0.2", "--load", "inf"], r"--load: .* got inf$"),
    "no load": (SIM + ["--speed", "0.2"], r"--load: give --run RUN_ID .*or --speed and --load"),
    "negative duration": (["simulate", "--speed", "0.2", "--load", "50", "--duration", "-1"],
                          r"--duration: expected a number ≥ 0\.004 and ≤ 3600 s, got -1\.0$"),
    "segment links that do not divide": (["simulate", "--speed", "0.2", "--load", "50", "--segment-links", "7"],
                                         r"--segment-links: .*must divide the 540 links.*choose one of \[1, 2"),
    "zero segment links": (["simulate", "--speed", "0.2", "--load", "50", "--segment-links", "0"],
                           r"--segment-links: expected a whole number ≥ 1, got 0$"),
    "time step beyond the limit": (SIM + ["--speed", "0.2", "--load", "50", "--time-step", "1"],
                                   r"--time-step: time step 1 s exceeds the stability limit .* use --time-step ≤ "),
    "time step that would never end": (SIM + ["--speed", "0.2", "--load", "50", "--time-step", "1e-12"],
                                       r"--time-step: expected a number ≥ 4\.88281e-07 s"),
    "time step rule misspelt": (SIM + ["--speed", "0.2", "--load", "50", "--time-step", "convergent"],
                                r"--time-step: expected 'converged' or 'stable' or a step in s, got 'convergent'$"),
    "--run without --dataset": (SIM + ["--run", "r1"], r"--run: needs --dataset"),
    "--run with --speed": (SIM + ["--run", "r1", "--dataset", ".", "--speed", "0.2"], r"--speed: not with --run"),
    "misspelt option": (["simulate", "--speeed", "0.2"],
                        r"unrecognized arguments: --speeed 0\.2 \(see jaxchain --help\)$"),
    "text for a number": (SIM + ["--speed", "fast", "--load", "50"], r"argument --speed: invalid float value: 'fast'"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_simulate_input_is_one_line_naming_the_option(capsys, case):
    argv, expected = CASES[case]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("jaxchain"), err
    assert re.search(expected, err.strip()), err


@pytest.mark.parametrize("mu0, expected", [("18.0", r"\[friction\.A\] mu0: expected a number in \[0, 5\], got 18\.0"),
                                           ("'x'", r"\[friction\.A\] mu0: expected a finite number, got 'x'"),
                                           ("nan", r"\[friction\.A\] mu0: expected a finite number, got nan")])
def test_bad_params_file_is_one_line_naming_table_and_key(tmp_path, capsys, mu0, expected):
    params = tmp_path / "params.toml"
    params.write_text(PARAMS.format(mu0=mu0))
    assert main(SIM + ["--speed", "0.2", "--load", "50", "--params", str(params)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"jaxchain simulate: error: {params}, ") and err.count("\n") == 1
    assert re.search(expected, err), err


@pytest.mark.parametrize("toml, expected", [
    ("[run]\nduration_s = 'long'\n", r"\[run\] duration_s: expected a number > 0 and ≤ 3600 s, got 'long'"),
    ("[run]\nduration_s = 1.0\nrun_in_s = 0.5\n[grid]\nspeed_m_s = [0.2, -0.1]\n",
     r"\[grid\] speed_m_s\[1\]: expected a number > 0 and ≤ 10 m/s"),
    ("[grid]\nspeed_m_s = { start = 0.1, stop = 0.2, num = -3 }\n",
     r"\[grid\] speed_m_s\.num: expected a whole number ≥ 1"),
    ("[run]\nrail = 'Q'\n", r"\[run\] rail: rail\(s\) \['Q'\] have no friction parameters; expected one of A, B"),
    ("[run]\nsegment_links = 7\n", r"\[run\] segment_links: .*must divide the 540 links"),
    ("[random]\nsamples = 3\nmu0 = { low = 0.3, high = 0.1 }\n", r"\[random\] mu0: expected low ≤ high"),
])
def test_bad_sweep_config_is_one_line_naming_table_and_key(tmp_path, capsys, toml, expected):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(toml)
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"jaxchain sweep: error: {cfg}, ") and err.count("\n") == 1, err
    assert re.search(expected, err), err
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_a_subcommands_own_refusal_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["fit-hysteresis", str(tmp_path), "--out", str(tmp_path / "o"), "--starts", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxchain fit-hysteresis: error: ") and "--starts" in err and err.count("\n") == 1


def test_fit_friction_reads_the_material_and_its_stds_from_a_hysteresis_fit(tmp_path):
    """Paper units to SI (×1000) for values and stds; a std that is missing or NaN is left out; a
    file without p1…p5 names the file and the field."""
    from fitting.cli_friction import material_from_hysteresis_fit
    from jaxchain.errors import DatasetError

    params = {f"p{i}": {"value": 1000.0 * i, "std": 0.5 * i} for i in range(1, 6)}
    params["p4"]["std"] = float("nan")
    del params["p5"]["std"]
    path = tmp_path / "hysteresis_fit.json"
    path.write_text(json.dumps({"params": params}), encoding="utf-8")
    material, std = material_from_hysteresis_fit(path)
    assert material.p2_N_per_m == 2.0e6 and material.p5_s_per_m == 5.0e6
    assert std == {"p1_N_per_m": 500.0, "p2_N_per_m": 1000.0, "p3_Ns_per_m": 1500.0}
    path.write_text(json.dumps({"params": {"p1": {"value": 1.0}}}), encoding="utf-8")
    with pytest.raises(DatasetError, match="params"):
        material_from_hysteresis_fit(path)
