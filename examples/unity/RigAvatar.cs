// RigAvatar: drives a Unity Humanoid avatar from edge's RIG/1 stream (skeleton/rig/<sensor>).
//
// NOT RUN IN UNITY. Written against Unity's documented API (Animator.GetBoneTransform,
// HumanBodyBones) and Eclipse Paho M2Mqtt 4.3, like SkeletonSubscriber.cs, but never compiled
// or run: there is no Unity on the machine it was written on. Treat it as a worked example of
// docs/rig.md, and expect to fix small things.
//
// What it does: each frame it takes the newest RIG/1 message, picks one body, converts every
// local rotation from edge's right-handed frame to Unity's left-handed one by mirroring z
// ((w, x, y, z) -> Quaternion(-x, -y, z, w); positions (x, y, z) -> (x, y, -z)), accumulates
// them down the bone table into world rotations G_b, and sets
//     bone.rotation = sensorOrigin.rotation * G_b * rest_b
// where rest_b is the bone's world rotation, relative to the avatar, captured at Start while the
// avatar stands in its T-pose facing its +z. The hips move to sensorOrigin * (x, y, -z).

using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;
using UnityEngine;
using uPLibrary.Networking.M2Mqtt;
using uPLibrary.Networking.M2Mqtt.Messages;

public class RigAvatar : MonoBehaviour
{
    // The RIG/1 bones (edge.core.rig.NAMES) and each one's parent in this list (-1: the camera).
    public static readonly string[] BoneNames = {
        "Hips", "Spine", "Chest", "Neck", "Head",
        "LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand",
        "LeftThumbProximal", "LeftMiddleProximal",
        "RightShoulder", "RightUpperArm", "RightLowerArm", "RightHand",
        "RightThumbProximal", "RightMiddleProximal",
        "LeftUpperLeg", "LeftLowerLeg", "LeftFoot",
        "RightUpperLeg", "RightLowerLeg", "RightFoot",
    };
    static readonly int[] Parent = {
        -1, 0, 1, 2, 3, 2, 5, 6, 7, 8, 8, 2, 11, 12, 13, 14, 14, 0, 17, 18, 0, 20, 21 };
    // the finger bones: their rest (thumb straight forward) is not a relaxed hand's
    static readonly bool[] Finger = {
        false, false, false, false, false, false, false, false, false, true, true,
        false, false, false, false, true, true, false, false, false, false, false, false };

    [Header("Broker (the edge appliance)")]
    public string host = "edge.local";
    public int port = 1883;
    [Tooltip("Sensor name: the topic is skeleton/rig/<sensor>.")]
    public string sensor = "demo";

    [Header("Avatar")]
    [Tooltip("The Humanoid avatar's Animator, its avatar standing in a T-pose facing +z at Start.")]
    public Animator avatar;
    [Tooltip("Where the Kinect stands (it looks along this transform's -z); empty: this object.")]
    public Transform sensorOrigin;
    [Tooltip("Body id to follow; empty follows the first tracked body of each frame.")]
    public string bodyId = "";
    [Tooltip("Move the hips to the tracked position (off: rotations only, the avatar stays put).")]
    public bool moveHips = true;
    [Tooltip("Also turn the thumb and middle-finger proximal bones (their rest is approximate).")]
    public bool driveFingers = false;

    public int FramesReceived { get; private set; }
    public string FollowedBody { get; private set; } = "";

    static readonly Dictionary<string, int> Index = BuildIndex();

    MqttClient client;
    readonly object gate = new object();
    string latest;  // newest payload, written on M2Mqtt's thread
    Transform[] bones;
    Quaternion[] rest;
    readonly Quaternion[] local = new Quaternion[BoneNames.Length];
    readonly Quaternion[] world = new Quaternion[BoneNames.Length];
    Vector3 hips;

    static Dictionary<string, int> BuildIndex()
    {
        var index = new Dictionary<string, int>();
        for (int b = 0; b < BoneNames.Length; b++) index[BoneNames[b]] = b;
        return index;
    }

    void Start()
    {
        if (avatar == null || !avatar.isHuman)
        {
            Debug.LogError("RigAvatar: needs the Animator of a Humanoid avatar");
            enabled = false;
            return;
        }
        if (sensorOrigin == null) sensorOrigin = transform;
        bones = new Transform[BoneNames.Length];
        rest = new Quaternion[BoneNames.Length];
        Quaternion toAvatar = Quaternion.Inverse(avatar.transform.rotation);
        for (int b = 0; b < BoneNames.Length; b++)
        {
            var id = (HumanBodyBones)Enum.Parse(typeof(HumanBodyBones), BoneNames[b]);
            bones[b] = avatar.GetBoneTransform(id);  // null for an optional bone the rig lacks
            if (bones[b] != null) rest[b] = toAvatar * bones[b].rotation;
        }
        try
        {
            client = new MqttClient(host, port, false, null, null, MqttSslProtocols.None);
            client.MqttMsgPublishReceived += OnMessage;
            client.Connect("unity-rig-" + Guid.NewGuid().ToString("N").Substring(0, 8));
            client.Subscribe(new[] { "skeleton/rig/" + sensor },
                             new[] { MqttMsgBase.QOS_LEVEL_AT_MOST_ONCE });
        }
        catch (Exception e)
        {
            Debug.LogError($"RigAvatar: cannot reach {host}:{port}: {e.Message}");
        }
    }

    // M2Mqtt's receive thread: keep only the newest frame; Unity objects are touched in Update.
    void OnMessage(object sender, MqttMsgPublishEventArgs e)
    {
        string text = Encoding.ASCII.GetString(e.Message);
        lock (gate) latest = text;
    }

    void Update()
    {
        string text;
        lock (gate) { text = latest; latest = null; }
        if (text == null || !Parse(text)) return;
        FramesReceived++;
        // world rotations down the table (parents come first), then onto the avatar's bones;
        // setting a parent first and its child after leaves both right in world space
        for (int b = 0; b < BoneNames.Length; b++)
        {
            world[b] = Parent[b] < 0 ? local[b] : world[Parent[b]] * local[b];
            if (bones[b] != null && (driveFingers || !Finger[b]))
                bones[b].rotation = sensorOrigin.rotation * world[b] * rest[b];
        }
        if (moveHips && bones[0] != null) bones[0].position = sensorOrigin.TransformPoint(hips);
    }

    static float F(string s) => float.Parse(s, NumberStyles.Float, CultureInfo.InvariantCulture);

    // One RIG/1 message: fill local[] and hips for the followed body; false if it is absent.
    bool Parse(string text)
    {
        string[] lines = text.Split('\n');
        if (lines.Length == 0 || !lines[0].StartsWith("RIG/1 ")) return false;
        bool inBody = false, found = false;
        int seen = 0;
        for (int i = 1; i < lines.Length; i++)
        {
            string[] w = lines[i].Split((char[])null, StringSplitOptions.RemoveEmptyEntries);
            if (w.Length == 0) continue;
            if (w[0] == "body")
            {
                if (found) break;  // the followed body is complete
                bool lost = w.Length == 3 && w[2] == "lost";
                inBody = !lost && w.Length >= 2 && (bodyId == "" || w[1] == bodyId);
                if (inBody) { FollowedBody = w[1]; found = true; }
                continue;
            }
            if (!inBody || w.Length < 7 || !Index.TryGetValue(w[0], out int b)) continue;
            // edge (w, x, y, z), right-handed -> Unity, z mirrored: Quaternion(-x, -y, z, w)
            local[b] = new Quaternion(-F(w[2]), -F(w[3]), F(w[4]), F(w[1]));
            if (b == 0 && w.Length >= 10) hips = new Vector3(F(w[7]), F(w[8]), -F(w[9]));
            seen++;
        }
        return found && seen == BoneNames.Length;
    }

    void OnDestroy()
    {
        if (client != null && client.IsConnected) client.Disconnect();
    }
}
