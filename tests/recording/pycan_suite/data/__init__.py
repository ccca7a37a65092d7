"""python-can 4.6.1 test/data (vendored, LGPL-3.0)."""
