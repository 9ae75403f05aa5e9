import sys

from ugotme.cli import main

sys.exit(main())
