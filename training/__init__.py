"""physhmr.training"""
