// SPDX-License-Identifier: GPL-3.0-or-later
// Copyright (C) 2026 the shapespace authors
//
// This program is free software: you can redistribute it and/or modify it
// under the terms of the GNU General Public License as published by the Free
// Software Foundation, either version 3 of the License, or (at your option)
// any later version. See LICENSE in this folder.
#include "filter_shapespace.h"
#include "ply_io.h"
#include "textured_obj.h"

#include <common/mlexception.h>
#include <vcg/complex/algorithms/update/bounding.h>
#include <vcg/complex/algorithms/update/normal.h>

#include <algorithm>
#include <limits>
#include <utility>
#include <vector>

#include <QDir>
#include <QFile>
#include <QFileInfo>
#include <QJsonArray>
#include <QImage>
#include <QJsonDocument>
#include <QJsonObject>
#include <QProcess>
#include <QProcessEnvironment>
#include <QStandardPaths>
#include <QTemporaryDir>

namespace {

// Parameter names: lower case, so that pymeshlab's keywords are the same.
const char* P_MODEL = "model";
const char* P_ALIGNMENT = "alignment";
const char* P_LANDMARKS = "landmarks";
const char* P_MODEL_LANDMARKS = "model_landmarks";
const char* P_TAU = "tau";
const char* P_BOX = "box";
const char* P_MAX_LEVEL = "max_level";
const char* P_SAMPLES = "samples";
const char* P_UNITS = "units";
const char* P_SEED = "seed";
const char* P_SIGMA = "sigma";
const char* P_OUTPUT = "output";
const char* P_KIND = "kind";
const char* P_COMPONENTS = "components";
const char* P_BASE = "base";
const char* P_LEVELS = "levels";
const char* P_PYTHON = "python";
const char* P_HEAD = "head";
const char* P_REPORT = "report";
const char* P_EXPRESSION = "expression";
const char* P_HEAD_EXPRESSION = "head_expression";

// marks a layer made by the fit filter (the fit layer becomes current: fitting it again is a mistake)
const char* FIT_LAYER_ATTRIBUTE = "shapespace_fit";
const double NO_VALUE = std::numeric_limits<double>::quiet_NaN();

const QStringList ALIGNMENTS = {"automatic", "landmarks", "none"};
const QStringList ALIGN_ARGS = {"auto", "landmarks", "none"};
const QStringList UNITS = {"auto", "mm", "cm", "m"};
// the core's FitOptions.expression (auto: not given, the core decides) and HeadOptions.head_expression
// (MeshLab's default: fitted, its host_default); tests/test_meshlab_plugin.py compares them with the records
const QStringList EXPRESSIONS = {"auto", "fit", "none"};
const QStringList HEAD_EXPRESSIONS = {"fitted", "neutral"};
const QStringList KINDS = {"global", "wavelet"};
const QStringList KIND_ARGS = {"pca", "wavelet"};

const char* CITATION =
	"<p>Method: A. Brunton, A. Salazar, T. Bolkart, S. Wuhrer, <i>Review of statistical "
	"shape spaces for 3D data with comparative analysis for human faces</i>, Computer Vision "
	"and Image Understanding 128 (2014) 1-17.</p>";

const char* PYTHON_HELP =
	"Python interpreter with the shapespace package. Empty: the environment variable "
	"SHAPESPACE_PYTHON (set by 'import shapespace_meshlab' in pymeshlab), else the interpreter "
	"in shapespace_python.txt beside the plugin (written by 'python -m shapespace_meshlab "
	"install-gui'), else the 'shapespace' command on PATH. Default: empty.";

// Shown under the dialog's "Show advanced settings": most users never need it.
RichParameter& pythonParam(RichParameterList& p)
{
	return p.addParam(RichString(P_PYTHON, "", "Python interpreter", PYTHON_HELP, true));
}

QString requireFile(const RichParameterList& par, const char* name, const QString& what)
{
	const QString path = par.getString(name).trimmed();
	if (path.isEmpty())
		throw MLException(QString("parameter '%1' is empty: give %2").arg(name, what));
	if (!QFileInfo(path).isFile())
		throw MLException(QString("parameter '%1': file not found: %2").arg(name, path));
	return QFileInfo(path).absoluteFilePath();
}

// the model parameter: a file, or a stored model's name (ict-local: no folder part, no such file) that the core resolves
QString requireModel(const RichParameterList& par)
{
	const QString text = par.getString(P_MODEL).trimmed();
	if (!text.isEmpty() && !QFileInfo(text).exists() && !text.contains('/') && !text.contains('\\'))
		return text;
	return requireFile(par, P_MODEL, "a model file (.npz, statismo .h5) or a stored model's name");
}

QJsonObject readJson(const QString& path)
{
	QFile f(path);
	if (!f.open(QIODevice::ReadOnly))
		throw MLException("shapespace wrote no report " + path);
	QJsonParseError err;
	QJsonDocument doc = QJsonDocument::fromJson(f.readAll(), &err);
	if (!doc.isObject())
		throw MLException("cannot parse the shapespace report: " + err.errorString());
	return doc.object();
}

QJsonObject parseJsonText(const QByteArray& text)
{
	QJsonParseError err;
	QJsonDocument doc = QJsonDocument::fromJson(text, &err);
	if (!doc.isObject())
		throw MLException("cannot parse the output of shapespace info: " + err.errorString());
	return doc.object();
}

// Copies of a layer's vertices, faces, quality and colour are made into a new
// layer only after everything has been read: a failure leaves md as it was.
MeshModel* addLayer(MeshDocument& md, const CMeshO& mesh, const QString& label, const Matrix44m& tr,
                    bool hasQuality, bool hasColor, bool hasWedgeUV = false)
{
	MeshModel* mm = md.addNewMesh(mesh, label, true);
	int mask = MeshModel::MM_VERTCOORD | MeshModel::MM_VERTNORMAL;
	if (hasWedgeUV) mask |= MeshModel::MM_WEDGTEXCOORD;
	if (mesh.fn > 0) mask |= MeshModel::MM_FACENORMAL;
	if (hasQuality) mask |= MeshModel::MM_VERTQUALITY;
	if (hasColor) mask |= MeshModel::MM_VERTCOLOR;
	mm->updateDataMask(mask);
	mm->cm.Tr = tr;
	vcg::tri::UpdateBounding<CMeshO>::Box(mm->cm);
	if (mm->cm.fn > 0) vcg::tri::UpdateNormal<CMeshO>::PerVertexNormalizedPerFace(mm->cm);
	return mm;
}

bool sameTopology(const CMeshO& a, const CMeshO& b)
{
	if (a.vn != b.vn || a.fn != b.fn || a.vert.size() != b.vert.size() || a.face.size() != b.face.size())
		return false;
	for (size_t i = 0; i < a.face.size(); ++i) {
		if (a.face[i].IsD() != b.face[i].IsD()) return false;
		if (a.face[i].IsD()) continue;
		for (int k = 0; k < 3; ++k)
			if (vcg::tri::Index(a, a.face[i].cV(k)) != vcg::tri::Index(b, b.face[i].cV(k)))
				return false;
	}
	return true;
}

}  // namespace

FilterShapespacePlugin::FilterShapespacePlugin()
{
	typeList = {FP_FIT, FP_SAMPLE, FP_TRAIN};
	for (ActionIDType t : types())
		actionList.push_back(new QAction(filterName(t), this));
}

QString FilterShapespacePlugin::pluginName() const
{
	return "FilterShapespace";
}

QString FilterShapespacePlugin::filterName(ActionIDType f) const
{
	switch (f) {
	case FP_FIT: return "Fit Statistical Shape Model";
	case FP_SAMPLE: return "Generate Statistical Shape Model Sample";
	case FP_TRAIN: return "Train Statistical Shape Model";
	default: assert(0); return QString();
	}
}

QString FilterShapespacePlugin::pythonFilterName(ActionIDType f) const
{
	switch (f) {
	case FP_FIT: return "fit_statistical_shape_model";
	case FP_SAMPLE: return "generate_statistical_shape_model_sample";
	case FP_TRAIN: return "train_statistical_shape_model";
	default: assert(0); return QString();
	}
}

QString FilterShapespacePlugin::filterInfo(ActionIDType f) const
{
	switch (f) {
	case FP_FIT:
		return QString(
			"Fits a statistical face shape model (a shapespace <tt>.npz</tt> file) to the current "
			"layer, a face scan (mesh or point cloud, in mm, cm or m), and adds the fitted face as "
			"the new layer '&lt;layer&gt; fit' in the scan's frame and units: vertex quality = "
			"distance to the scan (mm), vertex colours = error map (blue 0 mm to red 5 mm). The "
			"scan is not changed; the median, mean and max distance are written to the log.<br>"
			"The model is first aligned to the scan (automatic, from landmarks, or none), then the "
			"truncated nearest-neighbour energy (truncation <i>tau</i>, mm) is minimised with "
			"every parameter within &plusmn; <i>c</i> standard deviations.<br>"
			"pymeshlab returns median_distance_mm, mean_distance_mm, max_distance_mm, "
			"std_distance_mm (NaN when there is no value), coverage, energy, seconds, scale_to_mm, "
			"vertices and the fit-quality verdict: quality_ok and quality_reasons (their number); a "
			"poor fit is logged as a warning with its reasons, which the report file holds too. "
			"With 'Whole head', the layer '&lt;layer&gt; head' (the model's whole ICT head, UVs, the "
			"scan's colours as textures) is added too.<br>"
			"The fit layer becomes the current layer; select the scan layer again before the "
			"next fit (fitting a fit layer is refused).<br>"
			"Runs the shapespace command line (Python) in a child process.") + CITATION;
	case FP_SAMPLE:
		return QString(
			"Adds a new layer with a face drawn from a statistical shape model: the mean face "
			"(sigma 0) or a random face with parameters drawn from N(0, (sigma &sigma;_i)^2) "
			"with the given seed. Returns vertices.") + CITATION;
	case FP_TRAIN:
		return QString(
			"Trains a statistical shape model from all visible layers that have the same "
			"topology (vertex count and triangles) as the current layer, and writes it to a "
			"shapespace model file (.npz). Global: PCA after generalized Procrustes alignment; "
			"wavelet: per-coefficient PCA of linear B-spline lifting wavelets on a geometry image "
			"with the given base grid and levels. No layer is changed. Returns shapes, "
			"vertices, parameters and compactness (global) or grid_rows, grid_cols (wavelet).") +
			CITATION;
	default: assert(0); return QString();
	}
}

FilterPlugin::FilterClass FilterShapespacePlugin::getClass(const QAction* a) const
{
	switch (ID(a)) {
	case FP_FIT: return FilterPlugin::FilterClass(FilterPlugin::Remeshing | FilterPlugin::Measure);
	case FP_SAMPLE: return FilterPlugin::MeshCreation;
	case FP_TRAIN: return FilterPlugin::Other;
	default: assert(0); return FilterPlugin::Generic;
	}
}

FilterPlugin::FilterArity FilterShapespacePlugin::filterArity(const QAction* a) const
{
	switch (ID(a)) {
	case FP_FIT: return SINGLE_MESH;
	case FP_SAMPLE: return NONE;
	case FP_TRAIN: return VARIABLE;
	default: assert(0); return NONE;
	}
}

int FilterShapespacePlugin::getPreConditions(const QAction*) const
{
	return MeshModel::MM_NONE;
}

int FilterShapespacePlugin::postCondition(const QAction*) const
{
	// existing layers are never changed; new layers carry their own masks
	return MeshModel::MM_NONE;
}

RichParameterList FilterShapespacePlugin::initParameterList(const QAction* a, const MeshModel&)
{
	RichParameterList p;
	switch (ID(a)) {
	case FP_FIT:
		p.addParam(RichFileOpen(P_MODEL, "", {"*.npz", "*.h5"}, "Model file (.npz, .h5)",
			"The statistical shape model to fit: a shapespace .npz file from 'shapespace train' or "
			"the Train Statistical Shape Model filter (global PCA or local wavelet-PCA), a statismo / "
			"Scalismo / Basel Face Model .h5 or FLAME .npz file, or the name of a stored model "
			"('shapespace models list'; 'shapespace models import FILE' adds one). "
			"Required; no default."));
		p.addParam(RichEnum(P_ALIGNMENT, 0, ALIGNMENTS, "Initial alignment",
			"How the model is first placed on the scan (a similarity: rotation, translation, "
			"scale). automatic: spin images + RANSAC + ICP, no input needed; landmarks: from the "
			"landmarks file below; none: the scan is already in the model's frame. "
			"Default: automatic."));
		p.addParam(RichFileOpen(P_LANDMARKS, "", {"*.pp", "*.csv", "*.json", "*.txt"},
			"Landmarks file (.pp, .csv, .json, .txt)",
			"Scan landmarks, in the scan's coordinates and units, for 'landmarks' alignment "
			"(at least 3): a MeshLab picked-points file (.pp, from Edit > PickPoints) whose point "
			"names are the model's landmark names (e.g. right_eye_inner, nose_tip), CSV/JSON "
			"with names, or TXT in the order of 'Model landmark names'. Default: empty (none)."));
		p.addParam(RichString(P_MODEL_LANDMARKS, "", "Model landmark names",
			"Comma-separated model landmark names, one per point of the landmarks file, in its "
			"order. Default: empty (the names in the file, or the default eight for a TXT file)."));
		p.addParam(RichFloat(P_TAU, 10.0, "Truncation tau (mm)",
			"Distances from the fitted face to the scan are truncated at tau, in millimetres "
			"whatever the scan's units: scan points farther than tau (hair, shoulders, outliers) "
			"do not pull on the face. Default: 10 mm."));
		p.addParam(RichFloat(P_BOX, 1.0, "Hyper-box c (standard deviations)",
			"Every model parameter is kept within +/- c of its standard deviation: larger values "
			"follow the scan more closely and allow less likely faces. Default: 1."));
		p.addParam(RichInt(P_MAX_LEVEL, -1, "Finest wavelet level",
			"Wavelet (local) models only: the finest level of the geometry image to fit, from 0 "
			"(coarsest). Default: -1 (all levels); keep -1 for global models."));
		p.addParam(RichInt(P_SAMPLES, 50, "Samples per coefficient",
			"Wavelet (local) models only: values sampled per coefficient and sweep (more: slower, "
			"slightly more accurate). Default: 50."));
		p.addParam(RichEnum(P_EXPRESSION, 0, EXPRESSIONS, "Expression",
			"Fit the scan's facial expression (the model's ICT expression shapes, weights 0 to 1) together "
			"with the identity (fit), or take the scan as neutral (none); auto: fit when the model has "
			"expression shapes (models trained from an ICT-FaceKit head source), else none. The weights are "
			"in the report file (expression_weights). Default: auto."));
		p.addParam(RichEnum(P_UNITS, 0, UNITS, "Scan units",
			"Units of the scan's coordinates (mm, cm or m). auto infers them from the scan's size; "
			"the fit is added in the scan's units and the figures are reported in mm (scale_to_mm). "
			"Default: auto."));
		p.addParam(RichFileSave(P_REPORT, "", "*.json", "Report file",
			"Also save the fit's JSON report here (empty: none): distances, transform, landmarks and "
			"the fit-quality verdict with its reasons. Default: empty (no report file)."));
		p.addParam(RichBool(P_HEAD, false, "Whole head",
			"Also add the layer '<layer> head': the fit completed to the model's whole ICT-FaceKit head "
			"(models trained from an ICT head source), with per-wedge UVs and, for a coloured scan, the "
			"scan's colours (vertex colours, or the layer's texture through its UVs) baked into its "
			"textures. Default: off."));
		p.addParam(RichEnum(P_HEAD_EXPRESSION, 0, HEAD_EXPRESSIONS, "Head expression",
			"The head layer with the scan's fitted expression applied (fitted: it overlays the scan) or the "
			"neutral identity (neutral: the expression taken out). Whole head only. Default: fitted."));
		pythonParam(p);
		break;
	case FP_SAMPLE:
		p.addParam(RichFileOpen(P_MODEL, "", {"*.npz", "*.h5"}, "Model file (.npz, .h5)",
			"A shapespace model (.npz), a statismo .h5 or FLAME .npz file, or a stored model's name. "
			"Required; no default."));
		p.addParam(RichInt(P_SEED, 0, "Random seed",
			"Seed of the random parameters: the same seed gives the same face. Default: 0."));
		p.addParam(RichFloat(P_SIGMA, 1.0, "Sigma (standard deviations)",
			"The parameters are drawn from N(0, (sigma * sigma_i)^2); 0 gives the mean face. "
			"Default: 1."));
		pythonParam(p);
		break;
	case FP_TRAIN:
		p.addParam(RichFileSave(P_OUTPUT, "", "*.npz", "Model file to write (.npz)",
			"Where to write the trained model (.npz). Required; no default."));
		p.addParam(RichEnum(P_KIND, 0, KINDS, "Model kind",
			"global: PCA of the whole face; wavelet: local wavelet-PCA on a geometry image. "
			"Default: global."));
		p.addParam(RichInt(P_COMPONENTS, 0, "Components (global)",
			"Global models: number of PCA components to keep, at most shapes - 1. "
			"Default: 0 (the core's default)."));
		p.addParam(RichString(P_BASE, "5x7", "Base grid (wavelet)",
			"Wavelet models: base grid of the geometry image, WxH (vertices). Default: 5x7."));
		p.addParam(RichInt(P_LEVELS, 6, "Levels (wavelet)",
			"Wavelet models: subdivision levels of the geometry image. Default: 6."));
		pythonParam(p);
		break;
	default: assert(0);
	}
	return p;
}

std::map<std::string, QVariant> FilterShapespacePlugin::applyFilter(
	const QAction* action, const RichParameterList& par, MeshDocument& md, unsigned int&,
	vcg::CallBackPos* cb)
{
	switch (ID(action)) {
	case FP_FIT: return fit(par, md, cb);
	case FP_SAMPLE: return sample(par, md, cb);
	case FP_TRAIN: return train(par, md, cb);
	default: wrongActionCalled(action);
	}
	return {};
}

QByteArray FilterShapespacePlugin::runCore(const QString& pythonParam, const QStringList& args,
                                           const QList<QPair<QString, QString>>& rename)
{
	QString program = pythonParam.trimmed();
	if (program.isEmpty())
		program = QProcessEnvironment::systemEnvironment().value("SHAPESPACE_PYTHON").trimmed();
	if (program.isEmpty()) {
		// written by `python -m shapespace_meshlab install-gui` beside the plugin
		QFile cfg(QDir(pluginFileInfo().absolutePath()).filePath("shapespace_python.txt"));
		if (!pluginFileInfo().filePath().isEmpty() && cfg.open(QIODevice::ReadOnly | QIODevice::Text))
			program = QString::fromUtf8(cfg.readLine()).trimmed();
	}
	QStringList argv;
	if (!program.isEmpty()) {
		argv << "-m" << "shapespace";
	} else {
		program = QStandardPaths::findExecutable("shapespace");
		if (program.isEmpty())
			throw MLException(
				"no shapespace to run: set the 'python' parameter or SHAPESPACE_PYTHON to a Python "
				"interpreter with shapespace installed, run 'python -m shapespace_meshlab install-gui', "
				"or put the 'shapespace' command on PATH");
	}
	argv << args;
	log("running %s %s", qUtf8Printable(program), qUtf8Printable(argv.join(' ')));

	QProcess proc;
	proc.setProcessChannelMode(QProcess::SeparateChannels);
	// the core then names inputs as this filter does (its parameters), not as the command line
	QProcessEnvironment env = QProcessEnvironment::systemEnvironment();
	env.insert("SHAPESPACE_FRONT_END", "meshlab");
	proc.setProcessEnvironment(env);
	proc.start(program, argv);
	if (!proc.waitForStarted(-1))
		throw MLException(QString("cannot start %1: %2").arg(program, proc.errorString()));
	proc.closeWriteChannel();
	proc.waitForFinished(-1);
	const QByteArray out = proc.readAllStandardOutput();
	const QString err = QString::fromUtf8(proc.readAllStandardError()).trimmed();
	if (proc.exitStatus() != QProcess::NormalExit || proc.exitCode() != 0) {
		// the core prints one line "shapespace: error: <what>" and exits 1
		QString msg = err;
		for (const auto& r : rename) msg.replace(r.first, r.second);
		const QStringList lines = msg.split('\n', Qt::SkipEmptyParts);
		for (auto it = lines.crbegin(); it != lines.crend(); ++it)
			if (it->startsWith("shapespace: error:"))
				throw MLException(it->trimmed());
		QString tail = lines.isEmpty() ? QString("no message") : lines.last().trimmed();
		if (proc.exitStatus() != QProcess::NormalExit)
			throw MLException(QString("shapespace (%1) crashed: %2").arg(program, tail));
		throw MLException(QString("shapespace (%1) failed with exit code %2: %3")
		                      .arg(program).arg(proc.exitCode()).arg(tail));
	}
	return out;
}

std::map<std::string, QVariant> FilterShapespacePlugin::fit(
	const RichParameterList& par, MeshDocument& md, vcg::CallBackPos* cb)
{
	MeshModel* src = md.mm();
	if (src == nullptr || src->cm.vn == 0)
		throw MLException("the current layer is empty: load a scan first");
	if (vcg::tri::HasPerMeshAttribute(src->cm, FIT_LAYER_ATTRIBUTE))
		throw MLException(QString(
			"the current layer '%1' is a shapespace fit (the fit filter makes its layer current): "
			"select the scan layer first (pymeshlab: ms.set_current_mesh(<scan id>); MeshLab: click "
			"the scan in the Layer Dialog)").arg(src->label()));
	const QString model = requireModel(par);
	const int align = par.getEnum(P_ALIGNMENT);
	if (align < 0 || align >= ALIGN_ARGS.size())
		throw MLException("parameter 'alignment': must be automatic, landmarks or none");
	const QString landmarksParam = par.getString(P_LANDMARKS).trimmed();
	QString landmarks;
	if (align == 1) {
		landmarks = requireFile(par, P_LANDMARKS,
			"a landmarks file (MeshLab .pp picked points, CSV, JSON or TXT) for landmark alignment");
	} else if (!landmarksParam.isEmpty()) {
		landmarks = requireFile(par, P_LANDMARKS, "a landmarks file");
	}
	const int units = par.getEnum(P_UNITS);
	if (units < 0 || units >= UNITS.size())
		throw MLException("parameter 'units': must be auto, mm, cm or m");
	const int expression = par.getEnum(P_EXPRESSION);
	if (expression < 0 || expression >= EXPRESSIONS.size())
		throw MLException("parameter 'expression': must be auto, fit or none");
	const int headExpression = par.getEnum(P_HEAD_EXPRESSION);
	if (headExpression < 0 || headExpression >= HEAD_EXPRESSIONS.size())
		throw MLException("parameter 'head_expression': must be fitted or neutral");
	const QString reportParam = par.getString(P_REPORT).trimmed();
	if (!reportParam.isEmpty() && !QFileInfo(reportParam).absoluteDir().exists())
		throw MLException(QString("parameter 'report': folder %1 does not exist")
		                      .arg(QFileInfo(reportParam).absolutePath()));

	QTemporaryDir tmp;
	if (!tmp.isValid())
		throw MLException("cannot create a temporary folder: " + tmp.errorString());
	const QString scanPly = tmp.filePath("scan.ply");
	const QString fitPly = tmp.filePath("fit.ply");
	const QString report = tmp.filePath("fit.json");
	if (cb) cb(5, "shapespace: writing the scan");
	const bool wantHead = par.getBool(P_HEAD);
	// the scan goes as PLY (with its vertex colours for a head), or, when a head is asked for and the
	// layer has a texture, as OBJ + MTL + texture files with its UVs per corner (the core bakes it)
	QString scanFile = scanPly;
	int scanTextures = 0;
	if (wantHead) {
		const shapespace_obj::TextureCheck tex = shapespace_obj::check(*src);
		if (tex.usable) {
			scanFile = shapespace_obj::write(*src, tmp.path(), "scan");
			scanTextures = tex.textures;
			log("shapespace fit: the layer's %d texture(s) go to the head's bake", scanTextures);
		} else if (tex.textures > 0 || src->hasDataMask(MeshModel::MM_WEDGTEXCOORD)) {
			log(GLLogStream::WARNING, "shapespace fit: the layer's texture is not used for the head: %s",
			    qUtf8Printable(tex.why));
		}
	}
	if (scanFile == scanPly)
		shapespace_ply::write(src->cm, scanPly, wantHead && src->hasDataMask(MeshModel::MM_VERTCOLOR));

	QStringList args = {"fit", model, scanFile, "-o", fitPly, "--report", report,
	                    "--align", ALIGN_ARGS[align],
	                    "--tau", QString::number(double(par.getFloat(P_TAU)), 'g', 17),
	                    "--box", QString::number(double(par.getFloat(P_BOX)), 'g', 17),
	                    "--samples", QString::number(par.getInt(P_SAMPLES))};
	if (!landmarks.isEmpty()) args << "--landmarks" << landmarks;
	const QString modelLms = par.getString(P_MODEL_LANDMARKS).trimmed();
	if (!modelLms.isEmpty()) args << "--model-landmarks" << modelLms;
	if (par.getInt(P_MAX_LEVEL) >= 0) args << "--max-level" << QString::number(par.getInt(P_MAX_LEVEL));
	if (units > 0) args << "--units" << UNITS[units];
	if (expression > 0) args << "--expression" << EXPRESSIONS[expression];
	const QString headPly = tmp.filePath("head.ply");
	if (wantHead) args << "--head" << headPly << "--head-expression" << HEAD_EXPRESSIONS[headExpression];

	if (cb) cb(10, "shapespace: fitting");
	runCore(par.getString(P_PYTHON), args, {{scanFile, QString("layer '%1'").arg(src->label())}});

	if (cb) cb(90, "shapespace: reading the fit");
	CMeshO fitted;
	bool hasQ = false, hasC = false;
	shapespace_ply::read(fitPly, fitted, hasQ, hasC);
	CMeshO head;
	shapespace_ply::Wedges headUV;
	std::map<std::string, QImage> headTextures;
	if (wantHead) {
		bool q = false, c = false;
		shapespace_ply::read(headPly, head, q, c, &headUV);
		for (const std::string& name : headUV.textures) {      // read now: the folder goes away
			QImage img(tmp.filePath(QString::fromStdString(name)));
			if (img.isNull())
				throw MLException(QString("shapespace wrote no readable head texture %1").arg(QString::fromStdString(name)));
			headTextures[name] = img;
		}
	}
	const QJsonObject rep = readJson(report);
	const QJsonObject dist = rep.value("surface_distance_mm").toObject();
	const QJsonObject scan = rep.value("scan").toObject();
	double scale = rep.contains("scale_to_mm") ? rep.value("scale_to_mm").toDouble()
	                                           : scan.value("scale_to_mm").toDouble(1.0);
	// the report is strict JSON: null where there is no value (e.g. no vertex near the scan) -> NaN
	std::map<std::string, QVariant> out;
	out["median_distance_mm"] = dist.value("median").toDouble(NO_VALUE);
	out["mean_distance_mm"] = dist.value("mean").toDouble(NO_VALUE);
	out["max_distance_mm"] = dist.value("max").toDouble(NO_VALUE);
	out["std_distance_mm"] = dist.value("std").toDouble(NO_VALUE);
	out["coverage"] = rep.value("coverage").toDouble(NO_VALUE);
	out["energy"] = rep.value("energy").toObject().value("final").toDouble(NO_VALUE);
	out["seconds"] = rep.value("timings_s").toObject().value("total").toDouble(NO_VALUE);
	out["scale_to_mm"] = scale;
	out["vertices"] = int(fitted.vn);
	const QJsonObject quality = rep.value("quality").toObject();
	QStringList reasons;
	for (const QJsonValue& r : quality.value("reasons").toArray())
		reasons << r.toString();
	const bool poor = quality.value("verdict").toString() == "poor";
	out["quality_ok"] = !poor;
	out["quality_reasons"] = int(reasons.size());
	if (!reportParam.isEmpty()) {
		// the whole report, with the verdict's reasons (pymeshlab returns numbers only)
		const QString dest = QFileInfo(reportParam).absoluteFilePath();
		const QString part = dest + ".part";
		QFile::remove(part);
		if (!QFile::copy(report, part) || (QFile::exists(dest) && !QFile::remove(dest)) ||
		    !QFile::rename(part, dest)) {
			QFile::remove(part);
			throw MLException(QString("parameter 'report': cannot write %1").arg(dest));
		}
	}

	const QString srcLabel = src->label();
	const Matrix44m srcTr = src->cm.Tr;
	MeshModel* fit = addLayer(md, fitted, srcLabel + " fit", srcTr, hasQ, hasC);
	vcg::tri::Allocator<CMeshO>::AddPerMeshAttribute<int>(fit->cm, FIT_LAYER_ATTRIBUTE);
	if (wantHead) {
		// the whole head, with per-wedge UVs and the baked textures; the fit layer stays current
		const int fitId = fit->id();
		MeshModel* hl = addLayer(md, head, srcLabel + " head", srcTr, false, false, headUV.present);
		for (const auto& t : headTextures)
			hl->addTexture(t.first, t.second);
		vcg::tri::Allocator<CMeshO>::AddPerMeshAttribute<int>(hl->cm, FIT_LAYER_ATTRIBUTE);
		out["head_vertices"] = int(hl->cm.vn);
		out["head_textures"] = int(headTextures.size());
		out["scan_textures"] = scanTextures;
		md.setCurrentMesh(fitId);
		fit = md.getMesh(fitId);
		log("shapespace fit: head layer '%s': %d vertices, %d textures", qUtf8Printable(hl->label()),
		    hl->cm.vn, int(headTextures.size()));
	}
	log("shapespace fit: median %.3f mm, mean %.3f mm, max %.3f mm, %.0f %% within tau, %.1f s",
	    out["median_distance_mm"].toDouble(), out["mean_distance_mm"].toDouble(),
	    out["max_distance_mm"].toDouble(), 100 * out["coverage"].toDouble(), out["seconds"].toDouble());
	const QJsonObject weights = rep.value("expression_weights").toObject();
	if (!weights.isEmpty()) {
		// the scan's fitted expression, strongest first (all of them are in the report file)
		std::vector<std::pair<double, QString>> ws;
		for (auto it = weights.constBegin(); it != weights.constEnd(); ++it)
			ws.emplace_back(it.value().toDouble(0.0), it.key());
		std::sort(ws.begin(), ws.end(), [](const auto& a, const auto& b) { return a.first > b.first; });
		QStringList strongest;
		for (const auto& w : ws)
			if (w.first >= 0.1 && strongest.size() < 8) strongest << QString("%1 %2").arg(w.second).arg(w.first, 0, 'f', 2);
		log("shapespace fit: expression (%d shapes): %s", int(ws.size()),
		    strongest.isEmpty() ? "neutral (no weight above 0.1)" : qUtf8Printable(strongest.join(", ")));
	}
	if (poor)
		log(GLLogStream::WARNING, "shapespace fit: poor fit: %s", qUtf8Printable(reasons.join("; ")));
	if (cb) cb(100, "shapespace: done");
	return out;
}

std::map<std::string, QVariant> FilterShapespacePlugin::sample(
	const RichParameterList& par, MeshDocument& md, vcg::CallBackPos* cb)
{
	const QString model = requireModel(par);
	const double sigma = double(par.getFloat(P_SIGMA));
	if (!(sigma >= 0))
		throw MLException("parameter 'sigma': must be >= 0");
	QTemporaryDir tmp;
	if (!tmp.isValid())
		throw MLException("cannot create a temporary folder: " + tmp.errorString());
	const QString face = tmp.filePath("face.ply");
	if (cb) cb(10, "shapespace: sampling");
	runCore(par.getString(P_PYTHON), {"sample", model, "-o", face, "--seed", QString::number(par.getInt(P_SEED)),
	                                  "--sigma", QString::number(sigma, 'g', 17)});
	CMeshO mesh;
	bool hasQ = false, hasC = false;
	shapespace_ply::read(face, mesh, hasQ, hasC);
	const QString stem = QFileInfo(model).completeBaseName();
	const QString label = sigma == 0 ? stem + " mean" : QString("%1 sample %2").arg(stem).arg(par.getInt(P_SEED));
	Matrix44m id;
	id.SetIdentity();
	addLayer(md, mesh, label, id, hasQ, hasC);
	if (cb) cb(100, "shapespace: done");
	return {{"vertices", int(mesh.vn)}};
}

std::map<std::string, QVariant> FilterShapespacePlugin::train(
	const RichParameterList& par, MeshDocument& md, vcg::CallBackPos* cb)
{
	const QString output = par.getString(P_OUTPUT).trimmed();
	if (output.isEmpty())
		throw MLException("parameter 'output' is empty: give the model file to write (.npz)");
	const int kind = par.getEnum(P_KIND);
	if (kind < 0 || kind >= KIND_ARGS.size())
		throw MLException("parameter 'kind': must be global or wavelet");
	MeshModel* cur = md.mm();
	if (cur == nullptr || cur->cm.fn == 0)
		throw MLException("the current layer must be a triangle mesh (the training topology)");

	QTemporaryDir tmp;
	if (!tmp.isValid())
		throw MLException("cannot create a temporary folder: " + tmp.errorString());
	QDir folder(tmp.path());
	folder.mkdir("shapes");
	int n = 0, skipped = 0;
	if (cb) cb(5, "shapespace: writing the training shapes");
	for (MeshModel& m : md.meshIterator()) {
		if (!m.isVisible()) continue;
		if (!sameTopology(m.cm, cur->cm)) { ++skipped; continue; }
		shapespace_ply::write(m.cm, folder.filePath(QString("shapes/%1.ply").arg(n, 4, 10, QChar('0'))));
		++n;
	}
	if (n < 2)
		throw MLException(QString("training needs at least 2 visible layers with the current layer's "
		                          "topology, found %1").arg(n));
	if (skipped) log("shapespace train: %d visible layer(s) with another topology skipped", skipped);

	const QString outAbs = QFileInfo(output).absoluteFilePath();
	QStringList args = {"train", folder.filePath("shapes"), "-o", outAbs, "--kind", KIND_ARGS[kind]};
	if (kind == 0 && par.getInt(P_COMPONENTS) > 0)
		args << "--components" << QString::number(par.getInt(P_COMPONENTS));
	if (kind == 1)
		args << "--base" << par.getString(P_BASE).trimmed() << "--levels" << QString::number(par.getInt(P_LEVELS));
	if (cb) cb(10, "shapespace: training");
	runCore(par.getString(P_PYTHON), args);
	const QJsonObject info = parseJsonText(runCore(par.getString(P_PYTHON), {"info", outAbs, "--json"}));

	std::map<std::string, QVariant> out;
	out["shapes"] = n;
	out["vertices"] = info.value("vertices").toInt();
	out["parameters"] = info.value("parameters").toInt();
	if (info.contains("compactness")) {
		out["compactness"] = info.value("compactness").toDouble();
		out["components"] = info.value("components").toInt();
	}
	if (info.contains("grid")) {
		const QStringList rc = info.value("grid").toString().split('x');
		if (rc.size() == 2) {
			out["grid_rows"] = rc[0].toInt();
			out["grid_cols"] = rc[1].toInt();
		}
		out["levels"] = info.value("levels").toInt();
	}
	log("shapespace train: %d shapes -> %s", n, qUtf8Printable(outAbs));
	if (cb) cb(100, "shapespace: done");
	return out;
}

MESHLAB_PLUGIN_NAME_EXPORTER(FilterShapespacePlugin)
