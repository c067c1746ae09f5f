import os

os.environ.setdefault("CI", "1")  # keeps rerun-sdk analytics off in tests
