"""The simulator adapter: ``make_env``, observation -> scene, the road network, the action mapping and
:class:`~cilqr_agent.agent.policy.CILQRPolicy`. The only layer that reads highway-env objects while driving."""
