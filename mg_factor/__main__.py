from mg_factor.cli import main

raise SystemExit(main())
