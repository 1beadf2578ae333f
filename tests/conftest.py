"""Settings shared by every test process."""

import os

# pytest runs two worker processes (see pyproject.toml); on a GPU machine the first would
# otherwise reserve most of the device's memory and leave the second none.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
