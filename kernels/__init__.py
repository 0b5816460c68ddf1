"""OpenCL C sources of lscem, shipped as package data (see kernels/README in docs)."""
