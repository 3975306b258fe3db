import sys

from jointfree.cli import main

sys.exit(main())
