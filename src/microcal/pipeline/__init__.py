"""microcal.pipeline"""
