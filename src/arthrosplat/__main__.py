import sys

from arthrosplat.cli import main

sys.exit(main())
