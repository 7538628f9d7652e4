"""Robot drivers. Importing this package registers them all: each driver module must import without
its optional extra (it imports the extra in `connect()` and raises DriverUnavailableError if absent)."""

from pvp4real.actor.drivers import (
    fake,  # noqa: F401 - registers "fake"
    go2,  # noqa: F401 - registers "go2" (needs the go2 extra only to connect)
    ros2,  # noqa: F401 - registers "ros2"
)
