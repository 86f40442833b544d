import sys

from mpf6d.cli.main import main

sys.exit(main())
