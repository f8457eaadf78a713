"""mg_factor/frontends"""
