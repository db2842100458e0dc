"""Flight software of the space robot: the robot model, the workspace-fixation control laws, the controller node."""
