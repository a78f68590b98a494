from vascsim.cli import main

raise SystemExit(main())
