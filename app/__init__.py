"""Client-side jobs over the live services: demo recording, the main job, the benchmark.

Everything here talks to the services through `lensdff.shared.client.Client` only, so it
runs the same against a local stack or services spread over several hosts.
"""
