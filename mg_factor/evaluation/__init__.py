"""mg_factor/evaluation"""
