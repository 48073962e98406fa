"""GERMS (Malmir et al., BMVC 2015) per-frame features turned into 1 x K view grids.

GERMS films a robot hand turning a toy about one axis; every frame comes with the hand's joint
angle, a label and a track (video) id, and the authors supply one feature vector per frame. The
active-recognition setting needs, per video, one view per discrete pose, so each video becomes
one instance whose frames are binned by joint angle into K positions along the azimuth axis of
the view-grid format (docs/germs.md states every rule made here and why).

Reading is two passes: first the small per-frame arrays of every file (joints, labels, tracks,
names), so the class list and the angle bins are known for the whole dataset; then, file by
file, only the feature rows that land in the grid, so a 4096-d release never sits in memory
whole more than one file at a time.

One job per module: ``sources`` finds the files and their splits, ``readers`` reads MAT v5,
MAT v7.3 and pickle files (``validation`` checks what they hold), ``binning`` builds the class
list and the angle bins and bins each video, ``job`` drives it all (``prepare_germs``).
"""

from lar_cli.data.germs.binning import AngleBins, angle_bins, bin_video, class_table
from lar_cli.data.germs.config import GermsConfig, check_config
from lar_cli.data.germs.job import GermsSummary, prepare_germs, read_sources
from lar_cli.data.germs.readers import FrameFile, read_frames
from lar_cli.data.germs.sources import Source, find_sources, parse_source, split_of

__all__ = [
    "AngleBins",
    "FrameFile",
    "GermsConfig",
    "GermsSummary",
    "Source",
    "angle_bins",
    "bin_video",
    "check_config",
    "class_table",
    "find_sources",
    "parse_source",
    "prepare_germs",
    "read_frames",
    "read_sources",
    "split_of",
]
