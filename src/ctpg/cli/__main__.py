from ctpg.cli.main import main

raise SystemExit(main())
