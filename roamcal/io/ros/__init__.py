"""ROS messages into sensors, shared by the MCAP, ROS 1 and ROS 2 readers.

Layers, each importing only the ones before it:

- :mod:`~roamcal.io.ros.types`: topic and raw-message records, message definitions, typestores;
- :mod:`~roamcal.io.ros.mapping`: message type → sensor kind and stream columns, topic selection;
- :mod:`~roamcal.io.ros.build`: column-wise decoding, then stamps, drops and units per sensor;
- :mod:`~roamcal.io.ros.reader`: ROS 1 bags and ROS 2 bag folders read through rosbags.

The MCAP container has its own fast chunk reader, :mod:`roamcal.io.mcap`, which hands its
blocks to the same mapping and builder.
"""
