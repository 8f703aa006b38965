"""The seed paper's error analysis: image-coordinate changes per error factor.

For every star of a field and every turntable position of a cycle this module computes the
change of the star's pixel coordinates caused by a small error of the camera model,
``d = (x, y)(model with the error) − (x, y)(model without it)``, in two ways:

* **first order** (analytic): ``d₁ = Σ_p J_p · Δp`` with the analytic Jacobian of
  :meth:`zenith_astrometry.camera.CameraModel.jacobian`;
* **exact**: the difference of two evaluations of the full model.

The **second-order remainder** ``d − d₁`` is measured star by star and compared with an
independent second-order estimate ``½ Δpᵀ H Δp`` whose Hessian H is the central finite
difference of the analytic Jacobian (:func:`second_order`).

The error factors (design note, section 3, "the paper's four error factors") and how each
enters the model of :mod:`zenith_astrometry.camera`:

``dbeta_arcsec`` — turntable (transposition) error Δβ
    added to the frame's ``FrameState.dbeta_arcsec``, i.e. the image rotation
    θ = θ₀ + s·β + Δβ. Effect: a rotation about the pivot, tangential, ``|d| = r·Δβ``.
``dlon_arcsec``, ``dlat_arcsec`` — the paper's "optical-axis tilt" ΔΛ, ΔΦ
    the paper's equations carry this factor as errors of the station coordinates (Λ, Φ),
    so it is modelled that way: the station of the model is moved by (ΔΛ, ΔΦ) (ΔΛ is a
    change of longitude, a great-circle angle of ΔΛ·cos Φ). Effect: almost a uniform shift
    of F·√((ΔΛ cos Φ)² + ΔΦ²) px; what is not uniform is a rotation by ΔΛ·sin Φ about the
    pivot (turning the station about the Earth's axis turns the local azimuth reference)
    plus gnomonic terms of order F·Δ·ρ², ρ the field angle (:func:`shift_spread_bound`).
``axis_x_arcsec``, ``axis_y_arcsec`` — the physical optical-axis offset (a separate case)
    the offset of the optical axis from the turntable's rotation axis in
    :class:`~zenith_astrometry.camera.CameraModel` (camera-fixed, it turns with the
    turntable). The rotation axis stays imaged at the pivot by definition of the pivot, so
    this is *not* a shift: it only changes the tangent point of the projection and moves
    stars by at most ≈ ε·ρ²·F px (0.02 px at the paper camera's field edge for ε = 1′).
``dfocal_mm`` — focal-length error Δf
    the focal length of the model becomes f + Δf (F = f / pixel size). Effect: radial about
    the pivot, ``|d| = r·Δf/f`` — exactly linear in F, so first order is exact.
``dxc_px``, ``dyc_px`` — the paper's principal-point offset Δx′, Δy′
    the paper treats it as a uniform shift of all image coordinates, so it is modelled as a
    shift of the pivot (x_c, y_c) (exactly uniform; first order is exact). The model's own
    principal point ``ppx, ppy`` is the centre of the radial distortion and moves nothing
    when k1 = k2 = 0; it is not what the paper means.

Pixel coordinates are 0-based with x the column and the centre of the first pixel at
(0, 0); displacements are in pixels; error magnitudes are in arcseconds, millimetres or
pixels as their names say.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from zenith_astrometry.camera import (
    ARCSEC,
    CameraModel,
    FrameState,
    enu_matrix,
    vector_to_lonlat,
)
from zenith_astrometry.exceptions import InputError

__all__ = [
    "FACTOR_UNITS",
    "PAPER_POSITIONS_DEG",
    "CaseResult",
    "ErrorCase",
    "Factors",
    "StarField",
    "analyse",
    "catalog_field",
    "displacement",
    "paper_cases",
    "paper_model",
    "per_axis_bounds",
    "second_order",
    "shift_spread_bound",
    "synthetic_field",
]

#: the eight symmetric turntable positions of the paper's simulation (deg)
PAPER_POSITIONS_DEG = tuple(45.0 * k for k in range(8))

#: error factor -> (unit, the model parameter it moves, its Jacobian parameter name,
#: the factor converting the factor's unit into the Jacobian's unit)
FACTOR_UNITS: dict[str, tuple[str, str]] = {
    "dbeta_arcsec": ("arcsec", "theta"),
    "dlon_arcsec": ("arcsec", "lon"),
    "dlat_arcsec": ("arcsec", "lat"),
    "axis_x_arcsec": ("arcsec", "axis_x"),
    "axis_y_arcsec": ("arcsec", "axis_y"),
    "dfocal_mm": ("mm", "focal_px"),
    "dxc_px": ("px", "xc"),
    "dyc_px": ("px", "yc"),
}


@dataclass(frozen=True)
class Factors:
    """Error magnitudes of one case (zero where a factor is absent).

    Attributes
    ----------
    dbeta_arcsec : turntable error Δβ (arcsec), added to every frame's θ.
    dlon_arcsec, dlat_arcsec : the paper's optical-axis tilt as errors ΔΛ, ΔΦ of the station
        longitude and latitude (arcsec of longitude and of latitude).
    axis_x_arcsec, axis_y_arcsec : physical optical-axis offset from the rotation axis along
        the sensor's +x / +y axes (arcsec), added to the model's ``axis_*_arcsec``.
    dfocal_mm : focal-length error Δf (mm).
    dxc_px, dyc_px : the paper's principal-point offset Δx′, Δy′ (px), as a pivot shift.
    """

    dbeta_arcsec: float = 0.0
    dlon_arcsec: float = 0.0
    dlat_arcsec: float = 0.0
    axis_x_arcsec: float = 0.0
    axis_y_arcsec: float = 0.0
    dfocal_mm: float = 0.0
    dxc_px: float = 0.0
    dyc_px: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    def nonzero(self) -> dict[str, float]:
        return {k: v for k, v in self.as_dict().items() if v != 0.0}

    def jacobian_steps(self, model: CameraModel) -> dict[str, float]:
        """The factors in the units of :data:`~zenith_astrometry.camera.JACOBIAN_PARAMETERS`."""
        out = {}
        for name, value in self.nonzero().items():
            unit, param = FACTOR_UNITS[name]
            if unit == "arcsec":
                out[param] = value * ARCSEC
            elif unit == "mm":
                out[param] = value * 1000.0 / model.pixel_um
            else:
                out[param] = value
        return out

    def __add__(self, other: Factors) -> Factors:
        a, b = self.as_dict(), other.as_dict()
        return Factors(**{k: a[k] + b[k] for k in a})


def apply(model: CameraModel, frame: FrameState, factors: Factors):
    """The model and frame *with* the errors: (model', frame')."""
    m = model.replace(
        lon_deg=model.lon_deg + factors.dlon_arcsec / 3600.0,
        lat_deg=model.lat_deg + factors.dlat_arcsec / 3600.0,
        focal_mm=model.focal_mm + factors.dfocal_mm,
        xc=model.xc + factors.dxc_px,
        yc=model.yc + factors.dyc_px,
        axis_x_arcsec=model.axis_x_arcsec + factors.axis_x_arcsec,
        axis_y_arcsec=model.axis_y_arcsec + factors.axis_y_arcsec,
    )
    f = dataclasses.replace(
        frame, dbeta_arcsec=np.asarray(frame.dbeta_arcsec, dtype=float) + factors.dbeta_arcsec)
    return m, f


def displacement(model: CameraModel, lon_deg, lat_deg, frame: FrameState | None,
                 factors: Factors):
    """Image-coordinate changes of stars (L, B) (deg) caused by the errors ``factors``.

    Returns
    -------
    (dx1, dy1, dx, dy) : arrays (px) shaped like the stars: first order ``J·Δp`` and exact
        ``x(model with the errors) − x(model without them)``.
    """
    frame = frame or FrameState()
    lon = np.asarray(lon_deg, dtype=float)
    lat = np.asarray(lat_deg, dtype=float)
    steps = factors.jacobian_steps(model)
    dx1 = np.zeros(np.broadcast(lon, lat).shape)
    dy1 = np.zeros_like(dx1)
    if steps:
        jac = model.jacobian(lon, lat, frame, parameters=list(steps))
        for name, h in steps.items():
            dx1 = dx1 + jac[name][0] * h
            dy1 = dy1 + jac[name][1] * h
    x0, y0 = model.project(lon, lat, frame)
    m, f = apply(model, frame, factors)
    x1, y1 = m.project(lon, lat, f)
    return dx1, dy1, x1 - x0, y1 - y0


def second_order(model: CameraModel, lon_deg, lat_deg, frame: FrameState | None,
                 factors: Factors, rel_step: float = 1e-3):
    """Second-order estimate ``½ Δpᵀ H Δp`` of the remainder (exact − first order), in px.

    The Hessian H is the central finite difference of the analytic Jacobian along the
    direction Δp itself: ``Δpᵀ H Δp = [J(p + hΔp) − J(p − hΔp)]·Δp / (2h)``, evaluated with
    ``h = rel_step``. The estimate is independent of the exact difference it is compared
    with; their disagreement is of third order in Δp.
    """
    frame = frame or FrameState()
    lon = np.asarray(lon_deg, dtype=float)
    lat = np.asarray(lat_deg, dtype=float)
    steps = factors.jacobian_steps(model)
    if not steps:
        z = np.zeros(np.broadcast(lon, lat).shape)
        return z, z.copy()
    scaled = Factors(**{k: v * rel_step for k, v in factors.as_dict().items()})
    neg = Factors(**{k: -v * rel_step for k, v in factors.as_dict().items()})
    mp, fp = apply(model, frame, scaled)
    mm, fm = apply(model, frame, neg)
    jp = mp.jacobian(lon, lat, fp, parameters=list(steps))
    jm = mm.jacobian(lon, lat, fm, parameters=list(steps))
    qx = sum((jp[n][0] - jm[n][0]) * h for n, h in steps.items()) / (2 * rel_step)
    qy = sum((jp[n][1] - jm[n][1]) * h for n, h in steps.items()) / (2 * rel_step)
    return 0.5 * qx, 0.5 * qy


def shift_spread_bound(model: CameraModel, factors: Factors, rho_max: float) -> float:
    """First-order bound (px) of how far a tilt-type displacement departs from uniform.

    For a small rotation ω of the camera frame (components ω_x, ω_y across and ω_z along
    the optical axis) the gnomonic coordinates change by
    ``dX = ω_y(1 + X²) − ω_z Y − ω_x XY`` and ``dY = −ω_x(1 + Y²) + ω_z X + ω_y XY``, so
    every star's displacement differs from the pivot's by at most
    ``F·(|ω_z|·ρ + |ω_⊥|·ρ²)``, ρ the star's angular distance (rad, ρ ≤ ``rho_max``).

    The station errors rotate the local frame by ΔΦ about east and by ΔΛ about the Earth's
    axis, i.e. ``|ω_⊥| = √(ΔΦ² + (ΔΛ cos Φ)²)``, ``ω_z = ΔΛ sin Φ``; the physical
    optical-axis offset is a pure ω_⊥ = √(a_x² + a_y²) with the pivot held fixed.
    The bound holds to first order in the errors (add :func:`second_order` terms).
    """
    phi = np.radians(model.lat_deg)
    dlon = factors.dlon_arcsec * ARCSEC
    dlat = factors.dlat_arcsec * ARCSEC
    w_perp = np.hypot(dlat, dlon * np.cos(phi))
    w_z = abs(dlon * np.sin(phi))
    w_axis = np.hypot(factors.axis_x_arcsec, factors.axis_y_arcsec) * ARCSEC
    F = model.focal_px
    return float(F * (w_z * rho_max + (w_perp + w_axis) * rho_max**2))


def per_axis_bounds(model: CameraModel, factors: Factors) -> dict[str, float]:
    """The per-axis and radial bounds (px) of the focal and turntable displacements.

    ``(W/2)·Δf/f`` and ``(W/2)·Δβ`` (a star at the middle of a sensor edge) and the corner
    values ``(W/2)·√2·…`` (for a square sensor the largest distance from the centre).
    """
    half = max(model.width, model.height) / 2.0
    corner = np.hypot(model.width, model.height) / 2.0
    kf = abs(factors.dfocal_mm) / model.focal_mm
    kb = abs(factors.dbeta_arcsec) * ARCSEC
    return {
        "focal_per_axis_px": half * kf,
        "focal_corner_px": corner * kf,
        "turntable_per_axis_px": half * kb,
        "turntable_corner_px": corner * kb,
    }


# --- the paper's scenario ----------------------------------------------------------------

def paper_model() -> CameraModel:
    """The paper's simulated camera: 108° E, 33° N, f = 600 mm, 9 µm, 4096 × 4096 px.

    θ₀ = 0, sense +1, parity +1, pivot and optical axis at the sensor centre, no
    distortion (the paper's simulation states none of these otherwise).
    """
    return CameraModel(lon_deg=108.0, lat_deg=33.0, focal_mm=600.0, pixel_um=9.0,
                       width=4096, height=4096)


@dataclass(frozen=True)
class ErrorCase:
    """One case of the analysis: a name, a sentence, and its error magnitudes."""

    name: str
    description: str
    factors: Factors
    kind: str = "single"          # "single" or "composite"
    parts: tuple[str, ...] = ()   # for composites: the names of the single cases summed


def paper_cases() -> list[ErrorCase]:
    """The cases of ``errors --scenario paper`` (error magnitudes of the paper).

    Single factors: turntable Δβ = 1′, 2′; tilt ΔΛ = ΔΦ = 0.5′, 1′; focal Δf = 0.5, 1 mm;
    principal point (Δx′, Δy′) = (5, 3) px; plus the physical optical-axis offset
    a_x = a_y = 0.5′, 1′ (a separate case, not the paper's). Composites: all four paper
    factors at the smaller magnitudes (1′, 0.5′, 0.5 mm, (5, 3) px) and at the larger
    (2′, 1′, 1 mm, (5, 3) px).
    """
    cases = [
        ErrorCase("turntable_1arcmin", "turntable error Δβ = 1′", Factors(dbeta_arcsec=60.0)),
        ErrorCase("turntable_2arcmin", "turntable error Δβ = 2′", Factors(dbeta_arcsec=120.0)),
        ErrorCase("tilt_0.5arcmin", "optical-axis tilt as station errors ΔΛ = ΔΦ = 0.5′",
                  Factors(dlon_arcsec=30.0, dlat_arcsec=30.0)),
        ErrorCase("tilt_1arcmin", "optical-axis tilt as station errors ΔΛ = ΔΦ = 1′",
                  Factors(dlon_arcsec=60.0, dlat_arcsec=60.0)),
        ErrorCase("focal_0.5mm", "focal-length error Δf = 0.5 mm", Factors(dfocal_mm=0.5)),
        ErrorCase("focal_1mm", "focal-length error Δf = 1 mm", Factors(dfocal_mm=1.0)),
        ErrorCase("principal_point_5_3px",
                  "principal-point offset Δx′ = 5 px, Δy′ = 3 px (a pivot shift)",
                  Factors(dxc_px=5.0, dyc_px=3.0)),
        ErrorCase("optical_axis_0.5arcmin",
                  "physical optical-axis offset from the rotation axis a_x = a_y = 0.5′ "
                  "(pivot fixed; not the paper's factor)",
                  Factors(axis_x_arcsec=30.0, axis_y_arcsec=30.0)),
        ErrorCase("optical_axis_1arcmin",
                  "physical optical-axis offset from the rotation axis a_x = a_y = 1′ "
                  "(pivot fixed; not the paper's factor)",
                  Factors(axis_x_arcsec=60.0, axis_y_arcsec=60.0)),
    ]
    by_name = {c.name: c for c in cases}
    for label, parts in (
        ("composite_small", ("turntable_1arcmin", "tilt_0.5arcmin", "focal_0.5mm",
                             "principal_point_5_3px")),
        ("composite_large", ("turntable_2arcmin", "tilt_1arcmin", "focal_1mm",
                             "principal_point_5_3px")),
    ):
        total = Factors()
        for p in parts:
            total = total + by_name[p].factors
        desc = "all four paper factors: " + ", ".join(by_name[p].description for p in parts)
        cases.append(ErrorCase(label, desc, total, kind="composite", parts=parts))
    return cases


# --- star fields ---------------------------------------------------------------------------

@dataclass
class StarField:
    """Apparent Earth-fixed star directions of a field.

    Attributes
    ----------
    ids : catalogue ids (str).
    lon, lat : apparent topocentric Earth-fixed directions (L, B), deg.
    source : ``"synthetic"`` or ``"catalog"``.
    meta : how the field was made (seed, instant, catalogue, magnitude limit, ...).
    """

    ids: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    source: str
    meta: dict = field(default_factory=dict)


def synthetic_field(model: CameraModel, n: int = 267, seed: int = 2017) -> StarField:
    """A documented synthetic star field around the zenith of ``model``.

    ``n`` directions are drawn (``numpy.random.default_rng(seed)``) uniformly in the tangent
    plane about the zenith inside the circle that circumscribes the sensor (radius the
    half-diagonal, 2.49° for the paper camera), so that every turntable position sees a
    full sensor of stars: with the defaults about 170 stars per position (the paper
    camera's count; area ratio 2/π). Ids are ``"S0001"``, ``"S0002"``, ….
    """
    if n < 1:
        raise InputError("a synthetic star field needs at least one star")
    rng = np.random.default_rng(seed)
    r_max = np.hypot(model.width, model.height) / 2.0 / model.focal_px
    r = r_max * np.sqrt(rng.uniform(0.0, 1.0, n))
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    xi, eta = r * np.cos(a), r * np.sin(a)
    m = enu_matrix(model.lon_deg, model.lat_deg)
    v = m[2] + xi[:, None] * m[0] + eta[:, None] * m[1]
    lon, lat = vector_to_lonlat(v)
    ids = np.array([f"S{i + 1:04d}" for i in range(n)])
    return StarField(ids, np.asarray(lon), np.asarray(lat), "synthetic",
                     {"n": n, "seed": seed, "radius_deg": float(np.degrees(np.arctan(r_max))),
                      "distribution": "uniform in the tangent plane about the zenith"})


def catalog_field(model: CameraModel, time=None, mag_limit: float | None = None,
                  stars=None) -> StarField:
    """Real catalogue stars around the zenith of ``model`` at the instant ``time``.

    Uses :func:`zenith_astrometry.catalog.cone` (unless a catalogue-star Table ``stars``
    is given) and :func:`zenith_astrometry.apparent.apparent_places` (apparent topocentric
    Earth-fixed directions, ITRS, at the instant). ``time`` (anything
    :class:`astropy.time.Time` takes; default 2017-07-15T15:00:00 UTC, 23:00 Beijing time on
    a night of the paper's July 2017 observations). The cone is centred on the ICRS
    direction of the station's zenith at ``time`` with the sensor's half-diagonal plus 0.1°
    as radius; the site is the station (Λ, Φ) taken as geodetic coordinates at height 0.
    Raises :class:`~zenith_astrometry.exceptions.CatalogError` where the store is absent.
    """
    from astropy import units as u
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord
    from astropy.time import Time

    from zenith_astrometry import apparent

    try:
        t = Time("2017-07-15T15:00:00", scale="utc") if time is None else Time(time)
    except ValueError as exc:
        raise InputError(f"cannot read the instant {time!r}: {exc}") from exc
    site = EarthLocation.from_geodetic(model.lon_deg * u.deg, model.lat_deg * u.deg, 0 * u.m)
    radius = float(np.degrees(np.arctan(np.hypot(model.width, model.height) / 2.0
                                        / model.focal_px))) + 0.1
    if stars is None:
        from zenith_astrometry import catalog

        zen = SkyCoord(alt=90 * u.deg, az=0 * u.deg,
                       frame=AltAz(obstime=t, location=site, pressure=0 * u.hPa)).icrs
        stars = catalog.cone(float(zen.ra.deg), float(zen.dec.deg), radius,
                             mag_limit=mag_limit)
    elif mag_limit is not None:
        stars = stars[np.asarray(stars["mag"]) <= mag_limit]
    if len(stars) == 0:
        raise InputError("the catalogue has no star around the zenith at that instant")
    places = apparent.apparent_places(stars, site, t)
    return StarField(np.array([str(i) for i in stars["id"]]),
                     np.asarray(places["lon"], dtype=float),
                     np.asarray(places["lat"], dtype=float), "catalog",
                     {"time_utc": t.utc.isot, "cone_radius_deg": radius,
                      "mag_limit": mag_limit, "n_cone": len(stars),
                      "catalog_source": stars.meta.get("source"),
                      "catalog_release": stars.meta.get("release")})


# --- the analysis --------------------------------------------------------------------------

@dataclass
class CaseResult:
    """Per-star displacements of one case over the turntable positions (pixels, 0-based)."""

    case: ErrorCase
    ids: np.ndarray          # star id per row
    position: np.ndarray     # turntable position index per row
    rotation_deg: np.ndarray  # nominal turntable angle per row
    x: np.ndarray            # star pixel without the errors
    y: np.ndarray
    dx: np.ndarray           # first order
    dy: np.ndarray
    dx_exact: np.ndarray
    dy_exact: np.ndarray
    qx: np.ndarray           # second-order estimate of dx_exact − dx
    qy: np.ndarray
    d0x: np.ndarray | None = None   # exact displacement of the pivot (the zenith direction)
    d0y: np.ndarray | None = None   # in the row's frame
    spread_bound: float | None = None  # shift_spread_bound + 2·max|q| (tilt-type cases)

    @property
    def remainder(self):
        """Measured second-order remainder (exact − first order) per star (px, px)."""
        return self.dx_exact - self.dx, self.dy_exact - self.dy

    def stats(self) -> dict:
        """Largest ``|d|`` and largest fluctuation about the mean, per axis (px)."""
        rx, ry = self.remainder
        out = {
            "n_stars": len(self.dx),
            "max_abs_dx": _maxabs(self.dx),
            "max_abs_dy": _maxabs(self.dy),
            "fluct_dx": _maxabs(self.dx - self.dx.mean()) if len(self.dx) else np.nan,
            "fluct_dy": _maxabs(self.dy - self.dy.mean()) if len(self.dy) else np.nan,
            "mean_dx": float(self.dx.mean()) if len(self.dx) else np.nan,
            "mean_dy": float(self.dy.mean()) if len(self.dy) else np.nan,
            "max_abs_dx_exact": _maxabs(self.dx_exact),
            "max_abs_dy_exact": _maxabs(self.dy_exact),
            "fluct_dx_exact": (_maxabs(self.dx_exact - self.dx_exact.mean())
                               if len(self.dx) else np.nan),
            "fluct_dy_exact": (_maxabs(self.dy_exact - self.dy_exact.mean())
                               if len(self.dy) else np.nan),
            "max_abs_d": _maxabs(np.hypot(self.dx, self.dy)),
            "remainder_max_px": _maxabs(np.hypot(rx, ry)),
            "second_order_max_px": _maxabs(np.hypot(self.qx, self.qy)),
            "third_order_max_px": _maxabs(np.hypot(rx - self.qx, ry - self.qy)),
        }
        if self.d0x is not None:
            out["spread_about_pivot_px"] = _maxabs(np.hypot(self.dx_exact - self.d0x,
                                                            self.dy_exact - self.d0y))
        out["spread_bound_px"] = self.spread_bound
        return out

    def position_stats(self) -> list[dict]:
        out = []
        for k in np.unique(self.position):
            sel = self.position == k
            dx, dy = self.dx[sel], self.dy[sel]
            out.append({
                "position": int(k),
                "rotation_deg": float(self.rotation_deg[sel][0]),
                "n_stars": int(sel.sum()),
                "max_abs_dx": _maxabs(dx), "max_abs_dy": _maxabs(dy),
                "fluct_dx": _maxabs(dx - dx.mean()), "fluct_dy": _maxabs(dy - dy.mean()),
                "mean_dx": float(dx.mean()), "mean_dy": float(dy.mean()),
            })
        return out


def _maxabs(a) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.max(np.abs(a))) if a.size else float("nan")


def stars_on_sensor(model: CameraModel, field_: StarField, frame: FrameState):
    """Indices and pixels (x, y) of the field's stars imaged on the sensor in a frame.

    On the sensor means −0.5 ≤ x < W − 0.5 and −0.5 ≤ y < H − 0.5 (0-based pixel centres).
    """
    x, y = model.project(field_.lon, field_.lat, frame)
    ok = ((x >= -0.5) & (x < model.width - 0.5) & (y >= -0.5) & (y < model.height - 0.5))
    idx = np.flatnonzero(ok)
    return idx, x[idx], y[idx]


def analyse(model: CameraModel, field_: StarField, cases: list[ErrorCase],
            positions_deg=PAPER_POSITIONS_DEG, progress=None) -> list[CaseResult]:
    """Displacements of every star on the sensor in every turntable position, per case.

    The stars of each position are those of ``field_`` imaged on the sensor by the model
    without errors (:func:`stars_on_sensor`); all positions use the field's one instant.
    ``progress`` is an optional callable ``(done, total)``.
    """
    positions_deg = [float(b) for b in positions_deg]
    if not positions_deg:
        raise InputError("at least one turntable position is needed")
    per_pos = []
    for k, beta in enumerate(positions_deg):
        fr = FrameState(rotation_deg=beta)
        idx, x, y = stars_on_sensor(model, field_, fr)
        per_pos.append((k, beta, idx, x, y))
    if sum(len(p[2]) for p in per_pos) == 0:
        raise InputError("no star of the field falls on the sensor")
    ids = np.concatenate([field_.ids[p[2]] for p in per_pos])
    pos = np.concatenate([np.full(len(p[2]), p[0]) for p in per_pos])
    rot = np.concatenate([np.full(len(p[2]), p[1]) for p in per_pos])
    lon = np.concatenate([field_.lon[p[2]] for p in per_pos])
    lat = np.concatenate([field_.lat[p[2]] for p in per_pos])
    x = np.concatenate([p[3] for p in per_pos])
    y = np.concatenate([p[4] for p in per_pos])
    frame = FrameState(rotation_deg=rot)  # vectorised: one frame per row
    zlon = np.full(len(rot), float(model.lon_deg))
    zlat = np.full(len(rot), float(model.lat_deg))
    rho_max = float(np.max(np.hypot(x - model.xc, y - model.yc))) / model.focal_px
    results = []
    for i, case in enumerate(cases):
        dx1, dy1, dx, dy = displacement(model, lon, lat, frame, case.factors)
        qx, qy = second_order(model, lon, lat, frame, case.factors)
        _, _, d0x, d0y = displacement(model, zlon, zlat, frame, case.factors)
        f = case.factors
        tilt_type = (f.dbeta_arcsec == 0.0 and f.dfocal_mm == 0.0)
        # First-order bound plus the second-order terms of the star and of the pivot.
        bound = (shift_spread_bound(model, f, rho_max) + 2.0 * _maxabs(np.hypot(qx, qy)) + 1e-9
                 if tilt_type else None)
        results.append(CaseResult(case, ids, pos, rot, x, y, dx1, dy1, dx, dy, qx, qy,
                                  d0x, d0y, bound))
        if progress is not None:
            progress(i + 1, len(cases))
    return results
