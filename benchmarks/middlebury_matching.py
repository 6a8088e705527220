"""Benchmark ``polenet.stereo.match_points`` on the Middlebury 2014 scenes, beside OpenCV.

The benchmark itself is :mod:`polenet.stereo.middlebury_bench` (installed with the package, so that
``polenet bench matching DATA`` works without a checkout); this script runs it::

    python benchmarks/middlebury_matching.py DATA_DIR [--points 2000] [--seed 0] [--json OUT.json]
"""
import sys

from polenet.stereo.middlebury_bench import main

if __name__ == "__main__":
    sys.exit(main())
