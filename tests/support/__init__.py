"""What several test modules share: paths, waits, services in threads, processes, fixtures' data."""
