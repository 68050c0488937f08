"""``python -m mpf_ros <command>``."""

from mpf_ros.cli import main

raise SystemExit(main())
