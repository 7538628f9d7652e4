"""Robot drivers. Importing this package registers them all: each driver module must import without
its optional extra (it imports the extra in `connect()` and raises DriverUnavailableError if absent)."""
