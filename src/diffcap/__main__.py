from diffcap.cli import main

raise SystemExit(main())
