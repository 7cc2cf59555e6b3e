"""The coordinator: client registry, sessions and runs, scheduled triggers, time reference, collection."""
