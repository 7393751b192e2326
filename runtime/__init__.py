"""physhmr.runtime"""
