"""Damage an HDF5 file on disk the way a bad sector or a bit flip would."""
import h5py


def flip_chunk(path, name, k, offset=64, mask=0xFF):
    """XOR one byte (``mask``) ``offset`` bytes into chunk k of /name, found
    through h5py's chunk index: past HDF5's own checks, into the data."""
    with h5py.File(path, "r") as f:
        info = f[name].id.get_chunk_info(k)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + min(offset, info.size - 8))
        b = fh.read(1)
        fh.seek(-1, 1)
        fh.write(bytes([b[0] ^ mask]))
