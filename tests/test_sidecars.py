"""SCAMP-style .head (TPV) and astrometry.net-style .wcs (TAN-SIP) sidecars.

The reference is the camera model itself (CameraWCS); the sidecars are read back by
astropy.wcs (wcslib implements TPV and SIP independently of our fitting code).
"""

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
