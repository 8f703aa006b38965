"""Night (or station) means of cycle fixes: Φ, Λ, ξ, η with internal and external σ.

INPUTS are fix.json files or output folders (a cycle's: its fix.json; a campaign's: every
solved cycle's; a folder of cycle folders). Cycles of one station and one local night are
combined by weighted means of Φ and Λ·cos Φ, each with the internal σ (what the cycles' σ
promise) and the external σ (scaled by the scatter, √(χ²/(n − 1))); docs/combine.md. With
--stations (or a register station in the fixes, or --reference) the means are compared
with reference deflections of the vertical: differences, their σ and significance.
"""

from __future__ import annotations


def add_arguments(parser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="fix.json files or output folders (cycle or campaign)")
    parser.add_argument("--by", choices=("night", "station"), default="night",
                        help="group by station and local night (default) or by station "
                        "over all nights")
    parser.add_argument("--sigma", choices=("stat", "total"), default="stat",
                        help="weight the cycles by their statistical σ (default) or their "
                        "total σ (statistical + systematic budget)")
    ref = parser.add_mutually_exclusive_group()
    ref.add_argument("--stations", metavar="FILE",
                     help="station register (CSV/TOML, docs/deliverables.md) whose reference "
                     "DOV the means are compared with")
    ref.add_argument("--reference", metavar="XI,ETA[,SXI,SETA]",
                     help="one reference DOV (arcsec) for every station")
    parser.add_argument("--out", metavar="DIR",
                        help="write <by>s.json and <by>s.csv (nights.* or stations.*) here")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's results in --out")
    parser.add_argument("--json", action="store_true",
                        help="print the result as one JSON document on stdout")


def _reference(text):
    from zenith_astrometry.exceptions import InputError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 4):
        raise InputError(f"--reference wants XI,ETA or XI,ETA,SIGMA_XI,SIGMA_ETA in arcsec, "
                         f"not {text!r}")
    ref = {"xi_arcsec": vals[0], "eta_arcsec": vals[1], "source": "--reference"}
    if len(vals) == 4:
        ref.update(sigma_xi_arcsec=vals[2], sigma_eta_arcsec=vals[3])
    return ref


def run(args) -> int:
    import os

    from zenith_astrometry import atomic, combine
    from zenith_astrometry.commands import emit_json

    files = combine.fix_files(args.inputs)
    reference = None
    if args.reference:
        reference = _reference(args.reference)
    elif args.stations:
        reference = combine.register_references(args.stations, files)
    groups = combine.combine_fixes(files, by=args.by, reference=reference, sigma=args.sigma)
    name = "nights" if args.by == "night" else "stations"
    written = None
    if args.out:
        with atomic.output_folder(args.out, overwrite=args.overwrite, owner="combine",
                                  inputs=files) as tx:
            combine.write_means(groups, str(tx.path), name=name, by=args.by,
                                sigma=args.sigma)
        written = {k: os.path.join(str(tx.final), f"{name}.{k}") for k in ("json", "csv")}
    doc = {"by": args.by, "sigma_kind": args.sigma, "n_fixes": len(files),
           "n_groups": len(groups), "files": written, "groups": groups}
    if args.json:
        emit_json(doc)
        return 0
    for g in groups:
        la, lo = g["lat"], g["lon_sky"]
        ext = (f", external {la['sigma_external']:.3f}″/{lo['sigma_external']:.3f}″ "
               f"(χ²/dof {la['chi2'] / la['dof']:.2f}/{lo['chi2'] / lo['dof']:.2f})"
               if la["dof"] > 0 else "")
        print(f"{g['station']} {g['night'] or ''}: {g['n_cycles']} cycle(s)  "
              f"Φ = {g['lat_deg']:.8f}°  Λ = {g['lon_deg']:.8f}°  internal σ "
              f"{la['sigma_internal']:.3f}″/{lo['sigma_internal']:.3f}″{ext}")
        if g.get("dov"):
            d = g["dov"]
            print(f"    ξ = {d['xi_arcsec']:.3f}″  η = {d['eta_arcsec']:.3f}″")
        c = g.get("comparison")
        if c:
            print(f"    against {c['source']}: Δξ = {c['dxi_arcsec']:+.3f}″ "
                  f"({c['significance_xi']:+.1f}σ)  Δη = {c['deta_arcsec']:+.3f}″ "
                  f"({c['significance_eta']:+.1f}σ)")
    if written:
        print(f"wrote {written['json']} and {written['csv']}")
    return 0
