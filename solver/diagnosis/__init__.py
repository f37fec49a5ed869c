"""The diagnosis of a recording, step by step (SPEC §6, §7).

    candidates                how each effect unit is fitted: parameters, report, the search's hooks
    parameters                the candidates' parameters π in one vector, and the model they make
    problem                   `FitProblem`: what every fit of one diagnosis shares
    replay                    the model, by continuation, with its parameter sensitivities
    noise                     noise levels from the data, robust to model error
    outliers                  samples that jump away from their neighbours
    heldout                   held-out blocks stratified by motion, direction and load
    registration              the tracker frame: mapped predictions and their Jacobian
    fit                       Levenberg-Marquardt on physics and registration together
    holds                     the held samples, and a time delay's test on them
    select                    which effects the data support (BIC, held-out, holds)
    locate                    where a mismatch lives, in numbers and words
    inverse_statics           the extra moments the data ask for, on a named dictionary
    discover                  the dictionary's terms outside the library, fitted like effects
    pipeline                  all of it on one recording: `diagnose`
    stages                    the wall-clock time of each step
    workers                   independent fits and replays side by side in worker processes
"""
