"""microcal.correspond"""
