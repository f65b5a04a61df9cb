"""microcal.camera"""
