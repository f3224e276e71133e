"""The paper's protocol (§4.1, §5): ``runs`` trains folds × trials × methods, ``results`` reads the
finished runs back, ``report`` writes Tables 1–2 with p-values, ``figures`` Figures 3–6."""
