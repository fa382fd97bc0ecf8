#!/usr/bin/env Rscript
# Exports three 2-D landmark data sets bundled with the R package `shapes` (gorf.dat, gorm.dat,
# digit3.dat), and what shapes::procGPA computes for them, to JSON fixtures that
# tests/test_gpa_2d_landmarks.py compares procrustes.gpa against.
#
#   Rscript scripts/export_shapes_2d.R [output_dir]
#
# output_dir defaults to tests/data/shapes_2d next to this script's parent folder. Provenance,
# licence and what the fields mean: tests/data/shapes_2d/README.md.
#
# Numbers are written with 17 significant digits ("%.17g"), enough to round-trip any double;
# the JSON is emitted by the small writer below so that nothing beyond `shapes` is needed.

Sys.setenv(RGL_USE_NULL = "TRUE")  # shapes loads rgl; no display is needed
suppressPackageStartupMessages(library(shapes))

# procGPA iterates while the decrease of its normalised objective exceeds tol1 (rotation
# loop) and tol2 (the scale/rotate loop). 1e-20 is below one ulp of that objective for these
# data (about 1e-3 to 1e-2), so the loops run until the objective stops decreasing in float64.
TOL <- 1e-20
DATASETS <- c("gorf.dat", "gorm.dat", "digit3.dat")

args <- commandArgs(trailingOnly = TRUE)
if (length(args) >= 1) {
  out_dir <- args[1]
} else {
  file_arg <- grep("^--file=", commandArgs(trailingOnly = FALSE), value = TRUE)
  here <- if (length(file_arg)) dirname(normalizePath(sub("^--file=", "", file_arg[1]))) else "scripts"
  out_dir <- file.path(dirname(here), "tests", "data", "shapes_2d")
}
dir.create(out_dir, recursive = TRUE, showWarnings = FALSE)

## A minimal JSON writer -------------------------------------------------------------------
num <- function(v) {
  stopifnot(all(is.finite(v)))
  sprintf("%.17g", v)
}
str_json <- function(s) {
  s <- gsub("\\\\", "\\\\\\\\", s)
  s <- gsub("\"", "\\\\\"", s)
  s <- gsub("\n", " ", s)
  paste0("\"", s, "\"")
}
arr <- function(items) paste0("[", paste(items, collapse = ", "), "]")
obj <- function(fields, indent = "") {
  inner <- paste0(indent, "  ")
  body <- paste0(inner, str_json(names(fields)), ": ", unlist(fields), collapse = ",\n")
  paste0("{\n", body, "\n", indent, "}")
}
num_vec <- function(v) arr(num(as.vector(v)))
bool <- function(b) if (isTRUE(b)) "true" else "false"
# A k x 2 matrix as k points [x, y].
points_json <- function(mat) arr(vapply(seq_len(nrow(mat)), function(j) num_vec(mat[j, ]), ""))
# A k x 2 x n array as n configurations of k points [x, y].
configs_json <- function(a) {
  rows <- vapply(seq_len(dim(a)[3]), function(i) points_json(a[, , i]), "")
  paste0("[\n      ", paste(rows, collapse = ",\n      "), "\n    ]")
}

## One procGPA run ------------------------------------------------------------------------
run_gpa <- function(x, scale) {
  log <- capture.output(
    o <- procGPA(x, scale = scale, reflect = FALSE, eigen2d = FALSE, tol1 = TOL, tol2 = TOL,
                 tangentcoords = "residual", proc.output = TRUE, distances = TRUE,
                 pcaoutput = TRUE, alpha = 0, affine = FALSE)
  )
  settings <- obj(list(
    scale = bool(scale), reflect = "false", eigen2d = "false", tol1 = num(TOL), tol2 = num(TOL),
    tangentcoords = str_json("residual"), alpha = "0", affine = "false"
  ), "      ")
  obj(list(
    settings = settings,
    # iterations of the rotation loop, summed over procGPA's scale/rotate steps (from its
    # proc.output log); informative only
    rotation_iterations = as.character(length(grep("Rotation iteration", log))),
    scale_rotate_steps = as.character(length(grep("Scale/rotate step", log))),
    rotated = configs_json(o$rotated),
    mshape = points_json(o$mshape),
    size = num_vec(o$size),
    rho = num_vec(o$rho),
    rmsrho = num(o$rmsrho),
    rmsd1 = num(o$rmsd1),
    GSS = num(o$GSS),
    pcasd = num_vec(o$pcasd)
  ), "    ")
}

version <- as.character(packageVersion("shapes"))
licence <- packageDescription("shapes")$License
for (name in DATASETS) {
  env <- new.env()
  data(list = name, package = "shapes", envir = env)
  x <- get(name, envir = env)
  stopifnot(length(dim(x)) == 3, dim(x)[2] == 2)
  storage.mode(x) <- "double"
  json <- obj(list(
    dataset = str_json(name),
    generated_by = str_json("scripts/export_shapes_2d.R"),
    package = str_json("shapes"),
    package_version = str_json(version),
    package_license = str_json(licence),
    r_version = str_json(R.version.string),
    k = as.character(dim(x)[1]),
    m = as.character(dim(x)[2]),
    n = as.character(dim(x)[3]),
    landmarks = configs_json(x),
    procGPA = obj(list(scale_false = run_gpa(x, FALSE), scale_true = run_gpa(x, TRUE)), "  ")
  ))
  path <- file.path(out_dir, paste0(sub("\\.dat$", "", name), ".json"))
  writeLines(json, path)
  cat("wrote", path, "\n")
}
