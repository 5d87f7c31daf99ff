"""Dataset formats: bslam's own sequence folder and the layouts other VO/SLAM systems read, each read and written.

One module per format holds its reader *and* its writer, so a format's conventions are read in one place (and
its round trip is tested in ``tests/test_datasets_roundtrip.py``)::

    bslam_layout   SEQ/frames/, times.txt, camera.json, ground_truth.tum, ...   bslam's own (render writes it);
                   the Sequence types every reader returns
    tum_mono       images/ (or images.zip), times.txt, camera.txt, pcalib.txt, vignette.png   TUM monoVO / DSO
    euroc          mav0/cam0/data.csv + data/, sensor.yaml, imu0/, state_groundtruth_estimate0/   EuRoC MAV
    kitti          sequences/<name>/image_0/, times.txt, calib.txt, poses/<name>.txt   KITTI odometry
    ros            rosbag2/ folder or sequence.mcap (ROS 2 messages; written only)
    kalibr         camchain.yaml, imu.yaml next to the EuRoC, KITTI and ROS exports (written only)

Shared by them: :mod:`~bslam.datasets.lens` (lens models, undistortion onto a pinhole camera),
:mod:`~bslam.datasets.images` (PNG files, image folders), :mod:`~bslam.datasets.common` (the registry entry
type, parsing, ground truth at the frame times). :mod:`~bslam.datasets.registry` lists the formats once; it is
what ``bslam vo`` (:func:`open_sequence`, detection) and ``bslam export`` (:func:`export_sequence`) read.

Imports go one way: ``common``, ``lens``, ``images`` -> ``bslam_layout`` -> ``kalibr`` -> the format modules ->
``registry``; a format module never imports the registry (so a writer given a folder opens it as bslam's layout;
open a folder of another layout with :func:`open_sequence` first). Conventions are converted once, in the
format's module: pixel centres (bslam's pixel (0,0) centre is at (0.5, 0.5)), time (EuRoC nanoseconds, seconds
elsewhere), ground-truth frames (camera-to-world ``T_world_cam``, CV camera axes).
"""

from bslam.datasets.bslam_layout import DatasetSequence, Sequence
from bslam.datasets.registry import (
    EXPORT_FORMATS,
    FORMATS,
    LAYOUTS,
    check_frames,
    describe_sequence,
    detect_layout,
    export_sequence,
    get_format,
    open_sequence,
)

__all__ = [
    "Sequence",
    "DatasetSequence",
    "FORMATS",
    "LAYOUTS",
    "EXPORT_FORMATS",
    "get_format",
    "detect_layout",
    "open_sequence",
    "describe_sequence",
    "export_sequence",
    "check_frames",
]
