"""microcal.calibrate"""
