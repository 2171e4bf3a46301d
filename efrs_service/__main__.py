import sys

from efrs_service.cli import main

sys.exit(main())
