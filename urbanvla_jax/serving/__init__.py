"""Serving a policy to robots: the wire format, the websocket server, its light client and the robot's decision loop."""
