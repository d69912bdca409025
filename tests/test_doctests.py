import doctest

import pytest

import omnimap_core.interfaces.volumetric


@pytest.mark.parametrize("module", [omnimap_core.interfaces.volumetric])
def test_docstring_examples(module):
    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0
