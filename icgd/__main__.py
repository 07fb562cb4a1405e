import sys

from icgd.cli import main

sys.exit(main())
