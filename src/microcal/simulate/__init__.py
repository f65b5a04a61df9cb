"""microcal.simulate"""
