from rehabdata.cli import main

raise SystemExit(main())
