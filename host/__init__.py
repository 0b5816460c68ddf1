"""lscem: online volume rendering of confocal slice stacks in OpenCL."""

__version__ = "0.1.0"
