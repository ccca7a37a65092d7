"""python-can's generic reader/writer test suite (vendored from python-can 4.6.1, LGPL-3.0).

See the header of each file for its origin; used by ``tests/recording/test_canio_pycan_suite.py``.
"""
