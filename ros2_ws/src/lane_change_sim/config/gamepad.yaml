# teleop_joystick's mapping of sensor_msgs/Joy to commands (--ros-args -p mapping:=this_file.yaml).
# Default: the layout the ROS `joy` driver (SDL) reports for Xbox-style pads (Xbox 360/One, Logitech
# F310/F710 in X mode, 8BitDo in X mode); a PS4/PS5 pad under SDL uses the same axes and L1 = button 4.
throttle:            # longitudinal: +1 = full throttle (ax_max), -1 = full brake (ax_min)
  axis: 1            # left stick, up/down
  scale: 1.0         # the stick pushed up reads +1 on this axis
steer:               # lateral (LCV): +1 = full left (ay_max)
  axis: 0            # left stick, left/right (left reads +1)
  scale: 1.0
deadzone: 0.1        # |axis| below this reads 0; the rest is rescaled to 0..1
enable_button: 4     # dead-man (LB / L1): commands only while held; released -> fallback
