"""Policies, simulation environments, rollouts, success criteria and statistics."""
