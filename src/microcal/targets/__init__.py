"""microcal.targets"""
