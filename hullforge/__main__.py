from hullforge.cli import main

raise SystemExit(main())
