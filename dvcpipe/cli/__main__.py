import sys

from dvcpipe.cli import main

sys.exit(main())
