from zenith_astrometry.cli import main

raise SystemExit(main())
