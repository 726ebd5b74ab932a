"""Dataset subsets: selection language, merge, link/copy, splits, presets, overlap checks, data cards.

Entry points: :func:`mdnex.subset.build.make_subset`, :func:`mdnex.subset.presets.build_preset`,
:func:`mdnex.subset.overlap.check_overlap`, :func:`mdnex.subset.card.write_data_card`.
"""
