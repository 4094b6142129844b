"""The drone computer: estimator (EKF), controller (geometric + INDI), safety, MAVLink bridge, Zenoh link.

Imports nothing of the rest of the stack; installs with numpy, filterpy, eclipse-zenoh and pymavlink only.
"""
