"""SCAMP-style .head (TPV) and astrometry.net-style .wcs (TAN-SIP) sidecars.

The reference is the camera model itself (CameraWCS); the sidecars are read back by
astropy.wcs (wcslib implements TPV and SIP independently of our fitting code).
"""

import os

import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS

from zenith_astrometry.camera import CameraModel, FrameState
from zenith_astrometry.sidecars import (
    read_scamp_head,
    tpv_header,
    tpv_powers,
    write_anet_wcs,
    write_scamp_head,
)
from zenith_astrometry.wcs import CameraWCS, tan_sip_header


def _model():
    # A small, strongly distorted, mirrored camera with the distortion centre off the
    # sensor centre, so that odd and even, x- and y-asymmetric terms all matter.
    return CameraModel(lon_deg=13.4, lat_deg=52.5, focal_mm=100.0, pixel_um=9.0,
                       width=512, height=384, theta0_deg=23.0, parity=-1,
                       k1=10.0, k2=0.0, ppx=150.0, ppy=260.0)


def _sep_px(model, frame, wcs, x, y):
    cw = CameraWCS(model, frame)
    a0, b0 = cw.pixel_to_world_values(x, y)
    a1, b1 = wcs.all_pix2world(x, y, 0)
    from zenith_astrometry.camera import unit_vector

    v0, v1 = unit_vector(a0, b0), unit_vector(a1, b1)
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(v0, v1), axis=-1),
                                np.sum(v0 * v1, axis=-1)))
    return ang * 3600.0 / model.scale_arcsec


def test_tpv_term_numbering_follows_scamp():
    p = {k: (i, j) for k, i, j in tpv_powers(3)}
    # PV?_3 and PV?_11 are the radial terms r and r³ and are skipped.
    assert 3 not in p and 11 not in p
    assert p[0] == (0, 0) and p[1] == (1, 0) and p[2] == (0, 1)
    assert p[4] == (2, 0) and p[5] == (1, 1) and p[6] == (0, 2)
    assert p[7] == (3, 0) and p[10] == (0, 3)
    assert max(k for k, _, _ in tpv_powers(5)) == 22


def test_tpv_head_read_back_by_wcslib_within_stated_error(tmp_path):
    model, frame = _model(), FrameState(rotation_deg=70.0)
    approx = tpv_header(model, frame, order=3)
    path = tmp_path / "frame.head"
    write_scamp_head(str(path), approx, image_shape=(model.height, model.width))
    text = path.read_text()
    assert all(len(line) == 80 for line in text.splitlines())
    assert text.splitlines()[-1].strip() == "END"
    hdr = read_scamp_head(str(path))
    assert hdr["CTYPE1"].endswith("-TPV")
    wcs = WCS(hdr)
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.5, model.width - 0.5, 400)
    y = rng.uniform(-0.5, model.height - 0.5, 400)
    err = _sep_px(model, frame, wcs, x, y)
    stated = hdr["ZA_TPVER"]
    assert err.max() <= stated * 1.05 + 1e-9
    assert stated < 0.1  # order 3 takes up this distortion to a small fraction of a pixel
    # The distortion is large: a pure TAN (PV linear terms only) is pixels off.
    lin = hdr.copy()
    for key in list(lin.keys()):
        if key.startswith("PV") and key not in ("PV1_1", "PV2_1"):
            del lin[key]
    assert _sep_px(model, frame, WCS(lin), x, y).max() > 20 * stated + 0.1


def test_tpv_swapped_pv2_convention_would_be_caught():
    """If PV2 used (x', y') in PV1's order, wcslib would disagree: the check can fail."""
    model, frame = _model(), FrameState(rotation_deg=70.0)
    approx = tpv_header(model, frame, order=3)
    bad = approx.header.copy()
    powers = {(i, j): k for k, i, j in tpv_powers(3)}
    for (i, j), k in powers.items():
        if i != j and (j, i) in powers:
            bad[f"PV2_{k}"] = approx.header[f"PV2_{powers[(j, i)]}"]
    x, y = np.meshgrid(np.linspace(0, model.width - 1, 9), np.linspace(0, model.height - 1, 9))
    err = _sep_px(model, frame, WCS(bad), x.ravel(), y.ravel())
    assert err.max() > 10 * approx.max_error_px + 0.05


def test_tpv_error_decreases_with_order():
    model, frame = _model(), FrameState(rotation_deg=10.0)
    e2 = tpv_header(model, frame, order=2).max_error_px
    e3 = tpv_header(model, frame, order=3).max_error_px
    e5 = tpv_header(model, frame, order=5).max_error_px
    assert e5 < e3 < e2


# astrometry.net's .wcs files carry NAXIS = 0 (a header without an image); astropy warns.
@pytest.mark.filterwarnings("ignore:The WCS transformation has more axes:"
                            "astropy.wcs.wcs.FITSFixedWarning")
def test_anet_wcs_sidecar_matches_tan_sip(tmp_path):
    model, frame = _model(), FrameState(rotation_deg=200.0)
    sip = tan_sip_header(model, frame, order=3)
    path = tmp_path / "frame.wcs"
    write_anet_wcs(str(path), sip.header, sip.max_error_px,
                   image_shape=(model.height, model.width))
    with fits.open(path) as hdul:
        assert len(hdul) == 1 and hdul[0].data is None
        hdr = hdul[0].header
    assert hdr["IMAGEW"] == model.width and hdr["IMAGEH"] == model.height
    assert hdr["ZA_SIPER"] == pytest.approx(sip.max_error_px)
    wcs = WCS(hdr, relax=True)
    assert wcs.sip is not None
    x, y = np.meshgrid(np.linspace(-0.5, model.width - 0.5, 21),
                       np.linspace(-0.5, model.height - 0.5, 21))
    err = _sep_px(model, frame, wcs, x.ravel(), y.ravel())
    assert err.max() <= hdr["ZA_SIPER"] * 1.05 + 1e-9


def test_sidecar_writes_are_atomic(tmp_path):
    model = _model()
    approx = tpv_header(model, FrameState(), order=2)
    path = tmp_path / "a.head"
    write_scamp_head(str(path), approx)
    write_scamp_head(str(path), approx)  # overwrite in place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.head"]


# --- the established tools themselves (Debian's swarp and wcstools, where installed) -------

def _tool(*names):
    import shutil

    for n in names:
        path = shutil.which(n)
        if path:
            return path
    pytest.skip(f"{'/'.join(names)} not installed (Debian package; .ci/run installs it)")


def _celestial(hdr):
    """The same WCS with celestial axis names (the tools want RA/Dec; the maths is equal)."""
    h = hdr.copy()
    h["CTYPE1"] = h["CTYPE1"].replace("TLON", "RA--")
    h["CTYPE2"] = h["CTYPE2"].replace("TLAT", "DEC-")
    h["RADESYS"] = "ICRS"
    h["EQUINOX"] = 2000.0
    return h


def test_wcstools_reads_tpv_and_sip_within_stated_error(tmp_path):
    """WCSTools' xy2sky (its own WCS library) agrees with the model within the errors."""
    import subprocess

    xy2sky = _tool("xy2sky")
    model, frame = _model(), FrameState(rotation_deg=70.0)
    tpv = tpv_header(model, frame, order=3)
    sip = tan_sip_header(model, frame, order=3)
    cw = CameraWCS(model, frame)
    pts = [(0.0, 0.0), (model.width - 1.0, model.height - 1.0), (100.0, 300.0),
           (400.0, 20.0), (255.5, 191.5)]
    for name, hdr, stated in (("tpv.fits", _celestial(tpv.header), tpv.max_error_px),
                              ("sip.wcs", _celestial(sip.header), sip.max_error_px)):
        path = tmp_path / name
        if name.endswith(".wcs"):
            write_anet_wcs(str(path), hdr, stated, image_shape=(model.height, model.width))
        else:
            fits.PrimaryHDU(np.zeros((model.height, model.width), np.float32),
                            header=hdr).writeto(path)
        args = [xy2sky, "-d", "-n", "9", str(path)]
        for x, y in pts:
            args += [f"{x + 1:.3f}", f"{y + 1:.3f}"]  # the tool's pixels are 1-based
        out = subprocess.run(args, capture_output=True, text=True, check=True).stdout
        rows = [line.split() for line in out.strip().splitlines()]
        assert len(rows) == len(pts)
        ra = np.array([float(r[0]) for r in rows])
        dec = np.array([float(r[1]) for r in rows])
        a0, b0 = cw.pixel_to_world_values(np.array([p[0] for p in pts]),
                                          np.array([p[1] for p in pts]))
        from zenith_astrometry.camera import unit_vector

        v0, v1 = unit_vector(a0, b0), unit_vector(ra, dec)
        err = np.degrees(np.arctan2(np.linalg.norm(np.cross(v0, v1), axis=-1),
                                    np.sum(v0 * v1, axis=-1))) * 3600 / model.scale_arcsec
        # the tool prints 9 decimals of a degree (≈ 4e-6″): far below the stated errors
        assert err.max() <= stated * 1.05 + 1e-3, name


def test_swarp_resamples_with_the_head_file(tmp_path):
    """SWarp takes the solution from frame.head (TPV) as it is: stars resampled onto a plain
    TAN grid land where the model puts them; without the .head they would not."""
    import subprocess
    import sys

    from astropy.wcs import WCS as _WCS

    swarp = _tool("SWarp", "swarp")
    sys.path.insert(0, os.path.dirname(__file__))
    from starfield import render

    from zenith_astrometry import extraction

    model, frame = _model(), FrameState(rotation_deg=70.0)
    rng = np.random.default_rng(8)
    x = rng.uniform(20, model.width - 21, 60)
    y = rng.uniform(20, model.height - 21, 60)
    keep = [i for i in range(len(x))
            if all(np.hypot(x[i] - x[j], y[i] - y[j]) > 15 for j in range(i))]
    x, y = x[keep], y[keep]
    img = render((model.height, model.width), x, y, np.full(len(x), 40000.0), sigma=1.2,
                 sky=100.0, rng=rng)
    tpv = tpv_header(model, frame, order=3)
    head = _celestial(tpv.header)
    from zenith_astrometry.sidecars import TpvApproximation

    write_scamp_head(str(tmp_path / "frame.head"),
                     TpvApproximation(head, tpv.max_error_px, tpv.rms_error_px, 3),
                     image_shape=(model.height, model.width))
    fits.PrimaryHDU(img.astype(np.float32)).writeto(tmp_path / "frame.fits")
    cra, cdec = head["CRVAL1"], head["CRVAL2"]
    scale = model.scale_arcsec
    subprocess.run([swarp, "frame.fits", "-IMAGEOUT_NAME", "out.fits",
                    "-WEIGHTOUT_NAME", "out.weight.fits", "-CENTER_TYPE", "MANUAL",
                    "-CENTER", f"{cra:.8f},{cdec:.8f}", "-PIXELSCALE_TYPE", "MANUAL",
                    "-PIXEL_SCALE", f"{scale:.6f}", "-IMAGE_SIZE", "640,640",
                    "-PROJECTION_TYPE", "TAN", "-RESAMPLING_TYPE", "LANCZOS3",
                    "-SUBTRACT_BACK", "N", "-FSCALASTRO_TYPE", "NONE", "-WRITE_XML", "N",
                    "-VERBOSE_TYPE", "QUIET", "-COMBINE", "Y"],
                   cwd=tmp_path, check=True, capture_output=True)
    with fits.open(tmp_path / "out.fits") as hdul:
        out = hdul[0].data.astype(float)
        wout = _WCS(hdul[0].header)
    det = extraction.extract(np.nan_to_num(out, nan=100.0))
    cw = CameraWCS(model, frame)
    a, b = cw.pixel_to_world_values(x, y)
    px, py = wout.all_world2pix(a, b, 0)
    d = np.hypot(np.asarray(det["x"])[:, None] - px[None, :],
                 np.asarray(det["y"])[:, None] - py[None, :])
    nearest = d.min(axis=0)
    assert np.median(nearest) < 0.1 and np.quantile(nearest, 0.9) < 0.2
    # without the distortion terms the same stars would be pixels away
    lin = head.copy()
    for key in list(lin.keys()):
        if key.startswith("PV") and key not in ("PV1_1", "PV2_1"):
            del lin[key]
    ax, bx = _WCS(lin).all_pix2world(x, y, 0)
    qx, qy = wout.all_world2pix(ax, bx, 0)
    assert np.max(np.hypot(qx - px, qy - py)) > 2.0
