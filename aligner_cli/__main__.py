import sys

from aligner_cli.main import main

sys.exit(main())
