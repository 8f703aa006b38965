"""The instrument's calibration carried from cycle to cycle as priors (solver priors=).

Independent reference: for a linear Gaussian model a prior on one parameter combines with
the data's marginal estimate of it as an inverse-variance weighted mean. Two simulated
cycles A and B of one camera (no per-frame error, no clipping: the linear regime): B fitted
with A's F as a prior must give the weighted mean of A's and B's own F, with
σ = (σ_A⁻² + σ_B⁻²)^−½.
"""

import json
import math

import numpy as np
import pytest

from zenith_astrometry import simulate as S
from zenith_astrometry.exceptions import InputError
from zenith_astrometry.priors import load_priors
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle

KW = {"frame_sigma_arcsec": 0.0, "robust": False, "per_frame": False}


@pytest.fixture(scope="module")
def two_cycles():
    sc = S.scenario("paper", size=1024)
    cam = sc.camera()
    model0 = cam.replace(focal_mm=sc.focal_mm, xc=None, yc=None)
    rot = cycle_rotations(8)
    a = simulate_star_table(cam, rot, n_per_frame=25, sigma_px=0.05, seed=1)
    b = simulate_star_table(cam, rot, n_per_frame=25, sigma_px=0.05, seed=2)
    return cam, model0, fit_cycle(a, model0, **KW), b


def test_prior_is_the_weighted_mean_with_the_data(two_cycles):
    _, model0, sa, b = two_cycles
    sb = fit_cycle(b, model0, **KW)
    for name, key in (("focal_px", "focal_px"), ("xc", "xc"), ("theta0", "theta_deg")):
        f = 3600.0 if name == "theta0" else 1.0
        va, ea = sa.parameters[key] * f, sa.sigma[key] * f
        vb, eb = sb.parameters[key] * f, sb.sigma[key] * f
        pri = {name: (va, ea)}
        if name == "xc":
            pri["yc"] = (sa.parameters["yc"], sa.sigma["yc"])
        sp = fit_cycle(b, model0, priors=pri, **KW)
        w = np.array([1 / ea**2, 1 / eb**2])
        want = (w[0] * va + w[1] * vb) / w.sum()
        got = sp.parameters[key] * f
        sig = sp.sigma[key] * f
        # the REML scale of B's σ changes a little with the prior: 2 % of σ
        assert got == pytest.approx(want, abs=0.02 * eb), name
        assert sig == pytest.approx(1 / math.sqrt(w.sum()), rel=0.02), name
        (rep,) = [r for r in sp.prior_report if r["parameter"] == name]
        assert rep["prior"] == va and rep["sigma_prior"] == ea
        assert rep["moved"] == pytest.approx(got - va, abs=1e-9 * max(1.0, abs(va)))
        # the two cycles agree: the prior's normalised shift is a standard normal draw
        assert abs(rep["moved_sigma"]) < 3
        assert sp.to_dict()["priors"]
    # a prior far from the truth is pulled back by the data and says so
    bad = fit_cycle(b, model0, priors={"focal_px": (sa.parameters["focal_px"] + 20 *
                                                    sa.sigma["focal_px"],
                                                    sa.sigma["focal_px"])}, **KW)
    assert abs(bad.prior_report[0]["moved_sigma"]) > 5


def test_one_frame_pivot_under_a_prior(two_cycles):
    cam, model0, sa, b = two_cycles
    one = b[b["frame"] == 0]
    held = fit_cycle(one, model0, budget={"pivot_sigma_px": 0.0}, **KW)
    held_budget = fit_cycle(one, model0, **KW)   # the budget's default pivot uncertainty
    assert held.pivot_fixed
    pri = {"xc": (sa.parameters["xc"], sa.sigma["xc"]),
           "yc": (sa.parameters["yc"], sa.sigma["yc"])}
    free = fit_cycle(one, model0, priors=pri, **KW)
    assert not free.pivot_fixed
    # the pivot stays at its prior (one frame cannot move it) …
    assert free.parameters["xc"] == pytest.approx(sa.parameters["xc"], abs=0.1 * sa.sigma["xc"])
    assert free.sigma["xc"] == pytest.approx(sa.sigma["xc"], rel=0.05)
    # … and the station takes its uncertainty (it trades against the pivot)
    assert free.station()["sigma_lat_arcsec"] > held.station()["sigma_lat_arcsec"]
    # the measured pivot's prior (≈ 0.01 px) replaces the budget's default (2.5 px)
    assert free.station()["sigma_lat_arcsec"] < held_budget.station()["sigma_lat_arcsec"]
    err = (free.model.lat_deg - cam.lat_deg) * 3600
    assert abs(err) < 3 * free.station()["sigma_lat_arcsec"]


def test_load_priors_from_fix_and_toml(two_cycles, tmp_path):
    _, model0, sa, b = two_cycles
    doc = sa.to_dict()
    path = tmp_path / "fix.json"
    path.write_text(json.dumps(doc))
    pr = load_priors(str(path), scale=2.0)
    assert pr["parity"] == sa.model.parity and pr["sense"] == sa.model.sense
    assert pr["priors"]["focal_px"] == pytest.approx((sa.parameters["focal_px"],
                                                      2 * sa.sigma["focal_px"]))
    assert pr["priors"]["theta0"][0] == pytest.approx(sa.parameters["theta_deg"] * 3600)
    assert set(pr["priors"]) == {"focal_px", "theta0", "xc", "yc"}
    sp = fit_cycle(b, model0, priors=pr["priors"], parity=pr["parity"], sense=pr["sense"],
                   **KW)
    assert {r["parameter"] for r in sp.prior_report} == {"focal_px", "theta0", "xc", "yc"}
    toml = tmp_path / "priors.toml"
    toml.write_text("parity = 1\nsense = 1\n[priors]\n"
                    "focal_mm = { value = 150.1, sigma = 0.01 }\n"
                    "theta0_deg = { value = 0.5, sigma = 0.001 }\n")
    pt = load_priors(str(toml), pixel_um=9.0)
    assert pt["priors"]["focal_px"] == pytest.approx((150.1e3 / 9, 0.01e3 / 9))
    assert pt["priors"]["theta0"] == pytest.approx((1800.0, 3.6))
    only = load_priors(str(path), parameters=("focal_px",))
    assert set(only["priors"]) == {"focal_px"}
    for text, match in (("[priors]\nlat = { value = 1, sigma = 1 }\n", "unknown prior"),
                        ("[priors]\nxc = { value = 1, sigma = 0 }\n", "positive"),
                        ("[priors]\nfocal_mm = { value = 1, sigma = 1 }\n", "pixel size"),
                        ("[prior]\n", "unknown")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(InputError, match=match):
            load_priors(str(bad))
    with pytest.raises(InputError, match="go together"):
        fit_cycle(b, model0, priors={"xc": (1.0, 1.0)}, **KW)
    with pytest.raises(InputError, match="station takes none"):
        fit_cycle(b, model0, priors={"lat": (1.0, 1.0)}, **KW)


def test_fit_stars_prior_option(two_cycles, tmp_path, capsys):
    from zenith_astrometry.cli import main

    _, _, sa, b = two_cycles
    fix = tmp_path / "previous.json"
    fix.write_text(json.dumps(sa.to_dict()))
    tab = tmp_path / "b.ecsv"
    b.write(tab, format="ascii.ecsv")
    argv = ["fit-stars", str(tab), "--width", "1024", "--height", "1024", "--no-tan",
            "--focal-mm", "150", "--frame-sigma", "0", "--no-robust", "--prior", str(fix)]
    assert main([*argv, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    block = doc["priors"]
    assert block["source"] == str(fix) and block["scale"] == 1.0 and block["n"] == 4
    assert {p["parameter"] for p in block["parameters"]} == {"focal_px", "theta0", "xc", "yc"}
    assert all(abs(p["moved_sigma"]) < 3 for p in block["parameters"])
    assert block["chi2"] == pytest.approx(sum(p["moved_sigma"] ** 2
                                              for p in block["parameters"]))
    assert main(argv) == 0
    assert "priors (the instrument's calibration" in capsys.readouterr().out
    assert main([*argv[:-1], str(tmp_path / "none.json")]) == 2


def test_chain_priors_are_read_once_and_checked(two_cycles, tmp_path, capsys):
    """ChainOptions(priors=…): read at construction (a bad prior file fails before any
    frame is read: one line, exit 2, nothing written); the instrument file's [reduce]
    priors is relative to that file; a [tiltmeter] table in a prior file is refused."""
    from zenith_astrometry.chain import ChainOptions
    from zenith_astrometry.cli import main
    from zenith_astrometry.priors import solver_priors

    pri = tmp_path / "cal" / "priors.toml"
    pri.parent.mkdir()
    pri.write_text("sense = -1\n[priors]\nfocal_mm = { value = 600.0, sigma = 0.1 }\n"
                   "theta0_deg = { value = 0.5, sigma = 0.01 }\n")
    cfg = tmp_path / "cal" / "inst.toml"
    cfg.write_text('[reduce]\npriors = "priors.toml"\nprior_scale = 3\n')
    opts = ChainOptions.from_config(str(cfg))
    assert opts.priors["source"] == str(pri) and opts.priors["scale"] == 3
    # read once: a copy keeps the loaded priors; focal_mm waits for the pixel size
    assert opts.but(workers=1).priors is opts.priors
    kw = solver_priors(opts.priors, 9.0)
    assert kw["sense"] == -1 and "parity" not in kw
    assert kw["priors"]["focal_px"] == pytest.approx((600.0e3 / 9, 3 * 0.1e3 / 9))
    assert kw["priors"]["theta0"] == pytest.approx((1800.0, 3 * 36.0))
    with pytest.raises(InputError, match="pixel size"):
        solver_priors(opts.priors, None)
    with pytest.raises(InputError, match="no such prior file"):
        ChainOptions(priors=str(tmp_path / "nope.toml"))
    with pytest.raises(InputError, match="prior_scale"):
        ChainOptions(priors=str(pri), prior_scale=0)
    tilt = tmp_path / "tilt.toml"
    tilt.write_text("[tiltmeter]\nscale_x = 1.01\n")
    with pytest.raises(InputError, match="instrument file"):
        ChainOptions(priors=str(tilt))
    assert load_priors(str(tilt))["tiltmeter"] == {"scale_x": 1.01}   # the reader returns it
    two_cycles[3].write(tmp_path / "stars.ecsv", format="ascii.ecsv")
    assert main(["fit-stars", str(tmp_path / "stars.ecsv"), "--width", "1024", "--height",
                 "1024", "--priors", str(tilt)]) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln]
    assert len(err) == 1 and "[tiltmeter]" in err[0]
    out = tmp_path / "out"
    assert main(["reduce", str(tmp_path / "frame.fits"), "--out", str(out), "--priors",
                 str(tmp_path / "nope.toml")]) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln]
    assert len(err) == 1 and "no such prior file" in err[0]
    assert not out.exists()
