"""The vehicle graph: inputs → initial guess → graph (asking each sensor) → LM → extraction.

``inputs`` (frozen records from the stream and config), ``initial`` (the starting trajectory
and the IMU rotation), ``graph`` (the only place assembling the vehicle's GTSAM graph, factor
handles by sensor name), ``lm`` (hand-driven Levenberg–Marquardt), ``mounting`` (an estimated
IMU rotation's preintegration renewed at its solved value), ``extract`` (trajectory, marginals,
parameters, residuals), ``assemble`` (the one post-solve assembly of calibrate and track),
``fixedlag`` (the replay through GTSAM's fixed-lag smoothers) and ``calibrate`` (the
orchestration).
"""
