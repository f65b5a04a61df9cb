"""microcal.report"""
