"""A CPU reference foresight policy, a stand-in for the paper's foresight VLA (Sec. 3.1): state-based,
trained on scripted-expert demonstrations.

It implements ``b2ff_policy.protocol.ForesightPolicy`` on low-dim observations (``obs_mode="state"``,
no renderer), so the whole B2FF method runs and is tested on 2 CPU cores. A milestone is the policy's
predicted feature vector one decision chunk (L = 10 env steps) ahead.
"""
