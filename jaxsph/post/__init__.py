"""Post-processing: fragments by friends-of-friends, bound mass and size-frequency distributions
(:mod:`~jaxsph.post.fragments`), impact energetics and the published scaling laws
(:mod:`~jaxsph.post.energetics`), and the analysis of a run directory with its tables and figures
(:mod:`~jaxsph.post.analysis`)."""

from jaxsph.post.fragments import friends_of_friends, Fragments, properties, bound_mass, cumulative_sfd
from jaxsph.post.energetics import QStarLaw, qstar_law, specific_energy, largest_remnant_ba99, largest_remnant_ls2012
from jaxsph.post.analysis import analyze_snapshot, analyze_run

__all__ = ["friends_of_friends", "Fragments", "properties", "bound_mass", "cumulative_sfd", "QStarLaw", "qstar_law",
           "specific_energy", "largest_remnant_ba99", "largest_remnant_ls2012", "analyze_snapshot", "analyze_run"]
