from l4acados.cli import main

raise SystemExit(main())
