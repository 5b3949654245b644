"""roamcal: sensor self-calibration and offline pose tracking for ground vehicles.

One factor graph holds pose nodes and calibration-parameter nodes; every sensor
reading is a factor; a batch GTSAM solve estimates both (the ROAMFREE approach).
"""

__version__ = "0.1.0"
