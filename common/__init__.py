"""Shared by every process: wire protocol, key expressions, Zenoh setup, configs, policy nets, the fake robot."""
