"""The periodic box (minimum image, wrapping) and the Morton ordering of disks."""
