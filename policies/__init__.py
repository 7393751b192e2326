"""physhmr.policies"""
