from pomdpjax.cli import main

raise SystemExit(main())
