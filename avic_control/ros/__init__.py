"""The node kit every avic node uses: the ROS environment, the runtime (parameters, spin, stop),
the AvicNode base, the lockstep bookkeeping and message conversions."""
