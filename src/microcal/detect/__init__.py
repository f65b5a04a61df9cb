"""microcal.detect"""
