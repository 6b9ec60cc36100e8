import sys

from mitsuface.cli import main

sys.exit(main())
