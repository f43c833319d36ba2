"""The learned recoverability-aware selector (paper Sec. 3.3, App. C-D).

labels      ``b2ff collect-labels``: counterfactual recovery groups (App. D.3), one per context
"""
