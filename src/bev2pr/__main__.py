"""``python -m bev2pr …``: the ``bev2pr`` command (:mod:`bev2pr.app.cli`)."""
import sys

from bev2pr.app.cli import main

if __name__ == "__main__":
    sys.exit(main())
