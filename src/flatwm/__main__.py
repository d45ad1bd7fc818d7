from flatwm.cli import main

raise SystemExit(main())
