def test_extension_loads_as_bl_ext(ext):
    assert ext.__name__ == "bl_ext.prt_checkout.prt_lighting"
