"""mg_factor/io"""
