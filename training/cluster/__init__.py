"""Ray: the session, rollout actors, evaluation cells and PEW shards as tasks."""
