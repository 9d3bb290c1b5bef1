from bms_node.cli import main

raise SystemExit(main())
