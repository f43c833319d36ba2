"""Example adapters of outside foresight policies (``--policy b2ff_policy.examples.<module>:<factory>``)."""
