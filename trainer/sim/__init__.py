"""The vectorized fleet simulator: functional core, sensing, comms, beliefs, rewards, controllers, env."""
