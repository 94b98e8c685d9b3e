from companiond.cli import main

raise SystemExit(main())
