"""Dataset files in tests: compare two, or damage one on disk the way a bad
sector or a bit flip would."""
import h5py
import numpy as np

ARRAYS = ("inputs", "outputs", "status", "stance", "chunk_done")


def assert_same_dataset(p, q, attrs=False):
    """Every array of two complete dataset files equal byte for byte (NaNs
    included); with ``attrs``, every attribute equal too."""
    with h5py.File(p, "r") as a, h5py.File(q, "r") as b:
        for name in ARRAYS:
            x, y = a[name][:], b[name][:]
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert x.tobytes() == y.tobytes(), f"/{name} differs"
        assert bool(a.attrs["complete"]) and bool(b.attrs["complete"])
        if attrs:
            assert a.attrs.keys() == b.attrs.keys()
            for key in a.attrs:
                assert np.array_equal(np.asarray(a.attrs[key]), np.asarray(b.attrs[key])), key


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
