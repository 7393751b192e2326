"""physhmr.sim"""
