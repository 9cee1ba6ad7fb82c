"""Real clients' own flows, written as their users write them, run as scripts by the tests."""
