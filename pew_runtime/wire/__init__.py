"""The wire: ROS 2 messages and their CDR codecs, zenoh transport, rmw_zenoh's layout, bags."""
