//! The in-memory nuScenes index: the raw tables plus the reverse lookups the devkit builds.
//!
//! Loading keeps only what PGCM and the trainer use: key-frame `sample_data` (sweeps are
//! dropped while streaming) and the ego poses those key frames reference. Every reference the
//! index follows is checked once at load time, so later lookups cannot dangle and a broken
//! dataset is reported with the table, the record and the missing token. Duplicate tokens and
//! degenerate poses are refused at load too ([`super::checks`]).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::checks;
use super::records::{
    CalibratedSensor, Category, EgoPose, Instance, Log, Sample, SampleAnnotation, SampleData, Scene, Sensor,
};
use super::table_io::{TableError, read_table};
use crate::token::Token;

/// Errors from loading or querying the index.
#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    /// The version directory does not exist.
    #[error(
        "nuScenes version directory {0} does not exist (expected <dataroot>/<version>/ with the 13 table JSON files)"
    )]
    MissingVersion(PathBuf),
    /// A table file could not be read or parsed.
    #[error(transparent)]
    Table(#[from] TableError),
    /// A record references a token that its target table does not hold.
    #[error("{table} record {record} has {field} = {missing}, which is not in {target}.json")]
    Dangling {
        /// Table of the referencing record.
        table: &'static str,
        /// Token of the referencing record.
        record: String,
        /// The referencing field.
        field: &'static str,
        /// The unresolved token.
        missing: String,
        /// The table that should hold it.
        target: &'static str,
    },
    /// Two different records of a table share a token, so which one a reference means is
    /// ambiguous.
    #[error("{table}.json holds token {token} twice with different records (a reference to it is ambiguous)")]
    DuplicateToken {
        /// The table.
        table: &'static str,
        /// The repeated token.
        token: String,
    },
    /// A record holds a number no real dataset does (non-finite, a zero quaternion, a pose
    /// kilometres off the map).
    #[error("{table} record {record}: {field} = {value} {problem}")]
    BadValue {
        /// The table.
        table: &'static str,
        /// Token of the record.
        record: String,
        /// The field.
        field: &'static str,
        /// The value as written.
        value: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A query named a token that is not in the table.
    #[error("token {token} is not in {table}.json")]
    UnknownToken {
        /// Table looked in.
        table: &'static str,
        /// The token asked for.
        token: Token,
    },
    /// A sample has no key frame for the channel asked for.
    #[error("sample {sample} has no key-frame sample_data for channel {channel}")]
    MissingChannel {
        /// The sample.
        sample: Token,
        /// The channel name.
        channel: String,
    },
    /// A scene's `first_sample_token` / `next` chain is broken or does not match `nbr_samples`.
    #[error("scene {scene}: {problem}")]
    BrokenScene {
        /// The scene name.
        scene: String,
        /// What is wrong with its sample chain.
        problem: String,
    },
}

/// A loaded nuScenes version with devkit-style reverse indexes.
///
/// ```no_run
/// use nrseg_schemas::nuscenes::index::NuScenesIndex;
/// let index = NuScenesIndex::load("/data/nuscenes".as_ref(), "v1.0-trainval")?;
/// for scene in index.scenes() {
///     let location = index.location(scene)?;
///     for sample in index.scene_samples(scene) {
///         let cam = index.key_frame(sample.token, "CAM_FRONT")?;
///         println!("{} {} {}", scene.name, location, cam.filename);
///     }
/// }
/// # Ok::<(), nrseg_schemas::nuscenes::index::IndexError>(())
/// ```
#[derive(Debug)]
pub struct NuScenesIndex {
    dataroot: PathBuf,
    version: String,
    scenes: Vec<Scene>,
    logs: Vec<Log>,
    samples: Vec<Sample>,
    sample_data: Vec<SampleData>,
    calibrated: Vec<CalibratedSensor>,
    sensors: Vec<Sensor>,
    ego_poses: Vec<EgoPose>,
    annotations: Vec<SampleAnnotation>,
    categories: Vec<Category>,

    scene_of: HashMap<Token, usize>,
    log_of: HashMap<Token, usize>,
    sample_of: HashMap<Token, usize>,
    sample_data_of: HashMap<Token, usize>,
    calibrated_of: HashMap<Token, usize>,
    sensor_of: HashMap<Token, usize>,
    ego_pose_of: HashMap<Token, usize>,
    /// Key frames of each sample as (channel name, sample_data position).
    key_frames: Vec<Vec<(usize, usize)>>,
    /// Annotation positions of each sample.
    sample_annotations: Vec<Vec<usize>>,
    /// Category position of each annotation.
    annotation_category: Vec<usize>,
    /// Sample positions of each scene in time order.
    scene_samples: Vec<Vec<usize>>,
    /// File stem (basename without extension) of every key-frame file.
    by_basename: HashMap<String, usize>,
}

fn position<T>(records: &[T], token: impl Fn(&T) -> Token) -> HashMap<Token, usize> {
    records.iter().enumerate().map(|(i, r)| (token(r), i)).collect()
}

fn resolve(
    map: &HashMap<Token, usize>,
    token: Token,
    table: &'static str,
    record: Token,
    field: &'static str,
    target: &'static str,
) -> Result<usize, IndexError> {
    map.get(&token).copied().ok_or_else(|| IndexError::Dangling {
        table,
        record: record.to_string(),
        field,
        missing: token.to_string(),
        target,
    })
}

/// The file name without directory and extension: the key world models name their outputs by.
///
/// ```
/// use nrseg_schemas::nuscenes::index::file_stem;
/// assert_eq!(file_stem("samples/CAM_FRONT/n008__CAM_FRONT__15.jpg"), "n008__CAM_FRONT__15");
/// assert_eq!(file_stem("x/n008__LIDAR_TOP__15.pcd.bin"), "n008__LIDAR_TOP__15.pcd");
/// ```
pub fn file_stem(filename: &str) -> &str {
    let base = filename.rsplit('/').next().unwrap_or(filename);
    base.rsplit_once('.').map_or(base, |(stem, _)| stem)
}

struct Tables {
    scenes: Vec<Scene>,
    logs: Vec<Log>,
    samples: Vec<Sample>,
    sample_data: Vec<SampleData>,
    calibrated: Vec<CalibratedSensor>,
    sensors: Vec<Sensor>,
    ego_poses: Vec<EgoPose>,
    annotations: Vec<SampleAnnotation>,
    instances: Vec<Instance>,
    categories: Vec<Category>,
}

impl Tables {
    /// Reads the tables on two threads: the large sample_data/ego_pose pair (ego poses filtered
    /// by the key frames just read) on one, everything else on the other.
    fn read(dir: &Path) -> Result<Self, IndexError> {
        let t = |name: &str| dir.join(format!("{name}.json"));
        std::thread::scope(|s| {
            let frames = s.spawn(|| -> Result<_, TableError> {
                let sample_data: Vec<SampleData> = read_table(&t("sample_data"), |r: &SampleData| r.is_key_frame)?;
                let wanted: HashSet<Token> = sample_data.iter().map(|r| r.ego_pose_token).collect();
                let ego_poses = read_table(&t("ego_pose"), |r: &EgoPose| wanted.contains(&r.token))?;
                Ok((sample_data, ego_poses))
            });
            let scenes = read_table(&t("scene"), |_| true)?;
            let logs = read_table(&t("log"), |_| true)?;
            let samples = read_table(&t("sample"), |_| true)?;
            let calibrated = read_table(&t("calibrated_sensor"), |_| true)?;
            let sensors = read_table(&t("sensor"), |_| true)?;
            let annotations = read_table(&t("sample_annotation"), |_| true)?;
            let instances = read_table(&t("instance"), |_| true)?;
            let categories = read_table(&t("category"), |_| true)?;
            let (sample_data, ego_poses) = frames.join().expect("table reader thread panicked")?;
            Ok(Tables {
                scenes,
                logs,
                samples,
                sample_data,
                calibrated,
                sensors,
                ego_poses,
                annotations,
                instances,
                categories,
            })
        })
    }

    /// The tables with identical duplicate records dropped, after refusing tokens held by
    /// different records and degenerate rotations, translations and box sizes.
    fn checked(self) -> Result<Self, IndexError> {
        use checks::{MAX_GLOBAL_M, MAX_SENSOR_OFFSET_M, unique};
        let t = Tables {
            scenes: unique(self.scenes, "scene", |r| r.token)?,
            logs: unique(self.logs, "log", |r| r.token)?,
            samples: unique(self.samples, "sample", |r| r.token)?,
            sample_data: unique(self.sample_data, "sample_data", |r| r.token)?,
            calibrated: unique(self.calibrated, "calibrated_sensor", |r| r.token)?,
            sensors: unique(self.sensors, "sensor", |r| r.token)?,
            ego_poses: unique(self.ego_poses, "ego_pose", |r| r.token)?,
            annotations: unique(self.annotations, "sample_annotation", |r| r.token)?,
            instances: unique(self.instances, "instance", |r| r.token)?,
            categories: unique(self.categories, "category", |r| r.token)?,
        };
        for c in &t.calibrated {
            checks::rotation("calibrated_sensor", c.token, c.rotation)?;
            checks::translation("calibrated_sensor", c.token, c.translation, MAX_SENSOR_OFFSET_M)?;
        }
        for e in &t.ego_poses {
            checks::rotation("ego_pose", e.token, e.rotation)?;
            checks::translation("ego_pose", e.token, e.translation, MAX_GLOBAL_M)?;
        }
        for a in &t.annotations {
            checks::rotation("sample_annotation", a.token, a.rotation)?;
            checks::translation("sample_annotation", a.token, a.translation, MAX_GLOBAL_M)?;
            checks::size("sample_annotation", a.token, a.size)?;
        }
        Ok(t)
    }
}

impl NuScenesIndex {
    /// Loads `<dataroot>/<version>/` and builds the reverse indexes.
    pub fn load(dataroot: &Path, version: &str) -> Result<Self, IndexError> {
        let dir = dataroot.join(version);
        if !dir.is_dir() {
            return Err(IndexError::MissingVersion(dir));
        }
        let tables = Tables::read(&dir)?;
        Self::build(dataroot.to_path_buf(), version.to_owned(), tables)
    }

    fn build(dataroot: PathBuf, version: String, t: Tables) -> Result<Self, IndexError> {
        let t = t.checked()?;
        let scene_of = position(&t.scenes, |r| r.token);
        let log_of = position(&t.logs, |r| r.token);
        let sample_of = position(&t.samples, |r| r.token);
        let sample_data_of = position(&t.sample_data, |r| r.token);
        let calibrated_of = position(&t.calibrated, |r| r.token);
        let sensor_of = position(&t.sensors, |r| r.token);
        let ego_pose_of = position(&t.ego_poses, |r| r.token);
        let instance_of = position(&t.instances, |r| r.token);
        let category_of = position(&t.categories, |r| r.token);

        for s in &t.scenes {
            resolve(&log_of, s.log_token, "scene", s.token, "log_token", "log")?;
        }
        for s in &t.samples {
            resolve(&scene_of, s.scene_token, "sample", s.token, "scene_token", "scene")?;
        }
        let mut key_frames = vec![Vec::new(); t.samples.len()];
        let mut by_basename = HashMap::with_capacity(t.sample_data.len());
        for (i, sd) in t.sample_data.iter().enumerate() {
            let sample = resolve(&sample_of, sd.sample_token, "sample_data", sd.token, "sample_token", "sample")?;
            let cal = resolve(
                &calibrated_of,
                sd.calibrated_sensor_token,
                "sample_data",
                sd.token,
                "calibrated_sensor_token",
                "calibrated_sensor",
            )?;
            resolve(&ego_pose_of, sd.ego_pose_token, "sample_data", sd.token, "ego_pose_token", "ego_pose")?;
            let sensor = t.calibrated[cal].sensor_token;
            let sensor =
                resolve(&sensor_of, sensor, "calibrated_sensor", t.calibrated[cal].token, "sensor_token", "sensor")?;
            key_frames[sample].push((sensor, i));
            by_basename.insert(file_stem(&sd.filename).to_owned(), i);
        }
        let mut sample_annotations = vec![Vec::new(); t.samples.len()];
        let mut annotation_category = Vec::with_capacity(t.annotations.len());
        for (i, a) in t.annotations.iter().enumerate() {
            let sample = resolve(&sample_of, a.sample_token, "sample_annotation", a.token, "sample_token", "sample")?;
            let inst =
                resolve(&instance_of, a.instance_token, "sample_annotation", a.token, "instance_token", "instance")?;
            let cat = t.instances[inst].category_token;
            let cat = resolve(&category_of, cat, "instance", t.instances[inst].token, "category_token", "category")?;
            sample_annotations[sample].push(i);
            annotation_category.push(cat);
        }
        let scene_samples =
            t.scenes.iter().map(|scene| Self::chain(scene, &t.samples, &sample_of)).collect::<Result<Vec<_>, _>>()?;

        Ok(Self {
            dataroot,
            version,
            scenes: t.scenes,
            logs: t.logs,
            samples: t.samples,
            sample_data: t.sample_data,
            calibrated: t.calibrated,
            sensors: t.sensors,
            ego_poses: t.ego_poses,
            annotations: t.annotations,
            categories: t.categories,
            scene_of,
            log_of,
            sample_of,
            sample_data_of,
            calibrated_of,
            sensor_of,
            ego_pose_of,
            key_frames,
            sample_annotations,
            annotation_category,
            scene_samples,
            by_basename,
        })
    }

    /// Follows `first_sample_token` and `next` through a scene, checking the chain.
    fn chain(scene: &Scene, samples: &[Sample], sample_of: &HashMap<Token, usize>) -> Result<Vec<usize>, IndexError> {
        let broken = |problem: String| IndexError::BrokenScene { scene: scene.name.clone(), problem };
        let mut out = Vec::with_capacity(scene.nbr_samples as usize);
        let mut next = Some(scene.first_sample_token);
        while let Some(tok) = next {
            let i = *sample_of
                .get(&tok)
                .ok_or_else(|| broken(format!("sample {tok} in its chain is not in sample.json")))?;
            if samples[i].scene_token != scene.token {
                return Err(broken(format!("sample {tok} in its chain belongs to another scene")));
            }
            if out.len() > samples.len() {
                return Err(broken("its next links form a cycle".into()));
            }
            out.push(i);
            next = samples[i].next;
        }
        if out.len() != scene.nbr_samples as usize {
            return Err(broken(format!("nbr_samples is {} but its chain has {}", scene.nbr_samples, out.len())));
        }
        if samples[*out.last().expect("non-empty chain")].token != scene.last_sample_token {
            return Err(broken("its chain does not end at last_sample_token".into()));
        }
        Ok(out)
    }

    /// The dataset root the index was loaded from.
    pub fn dataroot(&self) -> &Path {
        &self.dataroot
    }

    /// The version directory name, e.g. `v1.0-trainval`.
    pub fn version(&self) -> &str {
        &self.version
    }

    /// All scenes in table order.
    pub fn scenes(&self) -> &[Scene] {
        &self.scenes
    }

    /// All samples in table order.
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    /// A scene by token.
    pub fn scene(&self, token: Token) -> Result<&Scene, IndexError> {
        self.scene_of.get(&token).map(|&i| &self.scenes[i]).ok_or(IndexError::UnknownToken { table: "scene", token })
    }

    /// A scene by its name (`scene-0001`).
    pub fn scene_by_name(&self, name: &str) -> Option<&Scene> {
        self.scenes.iter().find(|s| s.name == name)
    }

    /// A sample by token.
    pub fn sample(&self, token: Token) -> Result<&Sample, IndexError> {
        self.sample_of.get(&token).map(|&i| &self.samples[i]).ok_or(IndexError::UnknownToken { table: "sample", token })
    }

    /// The scene's samples in time order.
    pub fn scene_samples(&self, scene: &Scene) -> impl ExactSizeIterator<Item = &Sample> + '_ {
        let i = self.scene_of[&scene.token];
        self.scene_samples[i].iter().map(|&s| &self.samples[s])
    }

    /// The log a scene was cut from.
    pub fn log(&self, scene: &Scene) -> Result<&Log, IndexError> {
        self.log_of
            .get(&scene.log_token)
            .map(|&i| &self.logs[i])
            .ok_or(IndexError::UnknownToken { table: "log", token: scene.log_token })
    }

    /// The map location of a scene (`log.location`).
    pub fn location(&self, scene: &Scene) -> Result<&str, IndexError> {
        self.log(scene).map(|l| l.location.as_str())
    }

    /// A key-frame sample_data record by token.
    pub fn sample_data(&self, token: Token) -> Result<&SampleData, IndexError> {
        self.sample_data_of
            .get(&token)
            .map(|&i| &self.sample_data[i])
            .ok_or(IndexError::UnknownToken { table: "sample_data", token })
    }

    /// The key-frame sample_data of `channel` in `sample` (the devkit's `sample['data'][channel]`).
    pub fn key_frame(&self, sample: Token, channel: &str) -> Result<&SampleData, IndexError> {
        let i = *self.sample_of.get(&sample).ok_or(IndexError::UnknownToken { table: "sample", token: sample })?;
        self.key_frames[i]
            .iter()
            .find(|(sensor, _)| self.sensors[*sensor].channel == channel)
            .map(|&(_, sd)| &self.sample_data[sd])
            .ok_or_else(|| IndexError::MissingChannel { sample, channel: channel.to_owned() })
    }

    /// The calibration of the sensor that took `sd`.
    pub fn calibration(&self, sd: &SampleData) -> &CalibratedSensor {
        &self.calibrated[self.calibrated_of[&sd.calibrated_sensor_token]]
    }

    /// The sensor (channel, modality) that took `sd`.
    pub fn sensor(&self, sd: &SampleData) -> &Sensor {
        &self.sensors[self.sensor_of[&self.calibration(sd).sensor_token]]
    }

    /// The ego pose at `sd`'s timestamp.
    pub fn ego_pose(&self, sd: &SampleData) -> &EgoPose {
        &self.ego_poses[self.ego_pose_of[&sd.ego_pose_token]]
    }

    /// The sample's 3D boxes with their category names (the devkit's `sample['anns']`).
    pub fn annotations(
        &self,
        sample: Token,
    ) -> Result<impl Iterator<Item = (&SampleAnnotation, &str)> + '_, IndexError> {
        let i = *self.sample_of.get(&sample).ok_or(IndexError::UnknownToken { table: "sample", token: sample })?;
        Ok(self.sample_annotations[i]
            .iter()
            .map(|&a| (&self.annotations[a], self.categories[self.annotation_category[a]].name.as_str())))
    }

    /// The key-frame sample_data whose file has this stem: how a world model's output file
    /// (`<stem>.png`, `<stem>_gen_0.jpg`, ...) is paired with its real image.
    pub fn resolve_stem(&self, stem: &str) -> Option<&SampleData> {
        self.by_basename.get(stem).map(|&i| &self.sample_data[i])
    }

    /// The key-frame sample_data a world model's output file is named after: the file stem,
    /// or the stem without a trailing generation suffix `_gen_<k>` (MagicDrive).
    ///
    /// ```no_run
    /// # let index: nrseg_schemas::nuscenes::index::NuScenesIndex = unimplemented!();
    /// let sd = index.resolve_synthetic("out/CAM_FRONT/n008__CAM_FRONT__1533151603512404_gen_0.jpg");
    /// ```
    pub fn resolve_synthetic(&self, file_name: &str) -> Option<&SampleData> {
        let stem = file_stem(file_name);
        self.resolve_stem(stem).or_else(|| {
            let (base, k) = stem.rsplit_once("_gen_")?;
            k.bytes().all(|b| b.is_ascii_digit()).then(|| self.resolve_stem(base)).flatten()
        })
    }

    /// Number of key-frame sample_data records kept.
    pub fn key_frame_count(&self) -> usize {
        self.sample_data.len()
    }
}
