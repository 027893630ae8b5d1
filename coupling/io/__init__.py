"""File formats and output: records (HDF5), ParaView (XDMF), crush records, TOML scenes, JSON, units, atomic writes, progress lines."""
