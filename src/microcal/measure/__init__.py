"""microcal.measure"""
