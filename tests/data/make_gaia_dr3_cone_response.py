"""Write gaia_dr3_cone_response.vot: a small stored response in the form the Gaia archive
returns for gaia_online.cone_query(150.0, 30.0, 0.25, 14.0) (VOTable 1.4, the query's
columns, archive units, masked radial velocities and colours).

The values are synthetic (drawn here with a fixed seed, NOT real Gaia data) but realistic:
source_ids carry the level-12 nested HEALPix pixel of their position (source_id >> 35), as
Gaia's do; most faint stars have no radial velocity. Run from the repository root:
python tests/data/make_gaia_dr3_cone_response.py
"""

from pathlib import Path

import astropy.units as u
import numpy as np
from astropy.table import MaskedColumn, Table
from astropy_healpix import HEALPix

rng = np.random.default_rng(20160101)
n = 37
r = 0.25 * np.sqrt(rng.uniform(0, 1, n))
pa = rng.uniform(0, 2 * np.pi, n)
dec = 30.0 + r * np.cos(pa)
ra = 150.0 + r * np.sin(pa) / np.cos(np.radians(dec))
pix12 = HEALPix(nside=4096, order="nested").lonlat_to_healpix(ra * u.deg, dec * u.deg)
sid = (pix12.astype(np.int64) << 35) + rng.integers(0, 2**35, n)
g = np.sort(rng.uniform(9.5, 14.0, n))
bp_rp = rng.normal(0.9, 0.3, n)
rv = rng.normal(0, 30, n)
t = Table()
t["source_id"] = sid
t["ra"] = MaskedColumn(ra, unit="deg", description="Right ascension")
t["dec"] = MaskedColumn(dec, unit="deg", description="Declination")
t["pmra"] = MaskedColumn(rng.normal(-3, 8, n), unit="mas / yr")
t["pmdec"] = MaskedColumn(rng.normal(-5, 8, n), unit="mas / yr")
t["parallax"] = MaskedColumn(np.abs(rng.normal(1.2, 0.8, n)), unit="mas")
t["parallax"][3] = -0.21  # negative parallaxes occur in Gaia DR3
t["parallax_error"] = MaskedColumn(0.01 + 0.004 * (g - 9), unit="mas")
t["radial_velocity"] = MaskedColumn(rv, unit="km / s", mask=g > 12.0)
t["phot_g_mean_mag"] = MaskedColumn(g, unit="mag")
t["bp_rp"] = MaskedColumn(bp_rp, unit="mag", mask=np.arange(n) == 20)
out = Path(__file__).with_name("gaia_dr3_cone_response.vot")
t.write(out, format="votable", overwrite=True)
print(f"wrote {out} ({n} rows)")
