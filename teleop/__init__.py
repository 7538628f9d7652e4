"""The person's side: input devices, the takeover client, the simulated human, the status display."""
