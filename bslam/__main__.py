import sys

from bslam.cli import main

sys.exit(main())
