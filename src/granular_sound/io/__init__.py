"""Packing files (HDF5, GSD, extended XYZ), loading with relaxation, atomic writes."""
