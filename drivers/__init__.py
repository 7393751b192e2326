"""physhmr.drivers"""
