"""The daemon: the control loop and its collaborators, config, the socket server, sd_notify."""
