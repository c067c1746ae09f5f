import os

os.environ.setdefault("CI", "1")  # keeps rerun-sdk analytics off in tests


def pytest_addoption(parser):
    parser.addoption(
        "--timing",
        choices=("default", "strict"),
        default=None,
        help="strictness of tests/timing (default: $HMW_TIMING, else 'default'); see "
             "tests/timing/conftest.py",
    )
