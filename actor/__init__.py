"""The robot side: control loop, observation, arbitration and safety, drivers. Never imports SB3 or the learner."""
