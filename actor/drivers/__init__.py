"""Robot drivers. Importing this package registers them all: each driver module must import without
its optional extra (it imports the extra in `connect()` and raises DriverUnavailableError if absent)."""

from pvp4real.actor.drivers import fake  # noqa: F401 - registers "fake"
