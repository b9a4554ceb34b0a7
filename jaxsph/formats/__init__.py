"""Formats other tools read and write: XDMF for ParaView/VisIt, pkdgrav's ``.ss`` files, miluphcuda's
HDF5 initial conditions, CSV tables, and the conversions between them (``jaxsph convert``).

jaxsph's own HDF5 snapshots (miluphcuda's dataset names, SI units) are :mod:`jaxsph.io`'s; the
sphere snapshots of the N-body phase are :mod:`jaxsph.nbody.spheres`'.  README.md, "Formats", lists
every format with its units.
"""

from jaxsph.formats.convert import ConvertError, convert as convert_file
from jaxsph.formats.miluphcuda import InitialConditionError, read_initial_conditions
from jaxsph.formats.pkdgrav import SSFormatError, read_ss, write_ss
from jaxsph.formats.tables import TableError, read_table, write_table
from jaxsph.formats.xdmf import write_run as write_xdmf

__all__ = ["ConvertError", "InitialConditionError", "SSFormatError", "TableError", "convert_file",
           "read_initial_conditions", "read_ss", "read_table", "write_ss", "write_table", "write_xdmf"]
