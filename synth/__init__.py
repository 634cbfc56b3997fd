"""The project's own data, in the real datasets' formats (ShapeNet, ScanNet, Scan2CAD)."""
